"""What a material code, a family name and a campaign name may be, and file names built from them.

Codes and campaign names become file and folder names (`RUNS/<campaign>/round-N/thumbs/<code>.png`,
`data/scans/<code>.tif`), so they are held to what every file system, shell, URL and database
takes as it is:

- a **code** or **campaign name**: ASCII letters, digits, `.`, `_` and `-`, not starting with
  `.` or `-` (no hidden files, no `..`, nothing a command line reads as an option), at most
  `MAX_NAME` = 128 characters.  ASCII, so characters are bytes: 128 fits every backend's
  `String(200)` column and keeps the longest file name made from a code
  (`.CODE_roughness.tiff.PID.tmp`) far below the 255-byte limit of ext4, APFS and NTFS.
- a **family** (and a family's group): a lower-case slug (`french_terry`), at most
  `MAX_FAMILY` = 64 (`MAX_GROUP` = 32) characters, the columns' lengths.

`name_problem` says what is wrong with a value (import batches list every problem at once);
`check_code`, `check_campaign_name`, `check_family`, `check_group` raise `BadName`.  `safe_child`
is how a name joins a folder: it refuses anything that is not one plain entry of that folder
(also for names already in a catalog written before these rules).
"""

from __future__ import annotations

import string
from pathlib import Path

from catalog.errors import BadName

MAX_NAME = 128
MAX_FAMILY = 64
MAX_GROUP = 32

_NAME_CHARS = frozenset(string.ascii_letters + string.digits + "._-")
_SLUG_CHARS = frozenset(string.ascii_lowercase + string.digits + "_")


def rule(*, slug: bool = False, max_len: int | None = None) -> str:
    """The rule in words, for messages and docs."""
    if slug:
        return f"lower-case letters, digits and '_', at most {max_len or MAX_FAMILY} characters, a letter first"
    return (f"ASCII letters, digits, '.', '_' and '-', at most {max_len or MAX_NAME} characters, not starting "
            f"with '.' or '-' (it becomes a file name)")


def _shown(value: str, limit: int = 40) -> str:
    """`value` as a message shows it: quoted, control characters escaped, long ones cut."""
    return repr(value if len(value) <= limit else value[:limit] + "…")


def name_problem(value: str, what: str = "code", *, slug: bool = False, max_len: int | None = None) -> str | None:
    """Why `value` cannot be a `what` ("code", "campaign name", "family"…); None if it can.

    `slug`: the family rule (a lower-case slug) instead of the code rule."""
    chars = _SLUG_CHARS if slug else _NAME_CHARS
    limit = max_len or (MAX_FAMILY if slug else MAX_NAME)
    allowed = f"; {'an' if what[0] in 'aeiou' else 'a'} {what} may hold {rule(slug=slug, max_len=limit)}"
    if not isinstance(value, str) or not value:
        return f"{what} is empty{allowed}"
    if len(value) > limit:
        return f"{what} {_shown(value)} is {len(value)} characters long, the most is {limit}{allowed}"
    bad = next((ch for ch in value if ch not in chars), None)
    if bad is not None:
        kind = "a space" if bad == " " else repr(bad) if bad.isprintable() else f"a control character ({bad!r})"
        return f"{what} {_shown(value)} contains {kind}{allowed}"
    if value[0] in ".-" or (slug and not value[0].isalpha()):
        return f"{what} {_shown(value)} starts with {value[0]!r}{allowed}"
    return None


def check_code(code: str) -> str:
    """`code` if it may name a material; BadName saying why not."""
    return _check(code, "code")


def check_campaign_name(name: str, what: str = "campaign name") -> str:
    """`name` if it may name a campaign (it is a folder under the runs directory); BadName if not."""
    return _check(name, what)


def check_family(name: str) -> str:
    """`name` if it may name a family; BadName if not."""
    return _check(name, "family", slug=True)


def check_group(name: str) -> str:
    """`name` if it may name a family's group (woven, knit…); BadName if not."""
    return _check(name, "group", slug=True, max_len=MAX_GROUP)


def _check(value: str, what: str, **how) -> str:
    problem = name_problem(value, what, **how)
    if problem:
        raise BadName(problem)
    return value


def safe_child(folder: str | Path, name: str) -> Path:
    """`folder / name`, where `name` must be one plain entry of `folder` (never `..`, a separator
    or NUL), so a path built from a code or a campaign name cannot land outside its folder."""
    folder = Path(folder)
    if (not isinstance(name, str) or name in ("", ".", "..") or "/" in name or "\\" in name
            or "\0" in name):
        raise BadName(f"{_shown(str(name))} is not a plain file name; refusing to use it as a path under {folder} "
                      f"(a code or campaign name with '/' or '..'?)")
    return folder / name
