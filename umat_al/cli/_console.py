"""How commands print: every string as text, never as rich markup, control characters escaped.

Codes, reasons, paths and error messages come from users and their files: `[/red]` in a skip
reason, `[old]` in a folder name or an ESC sequence in a manifest cell must be printed as they
are, not restyle the line, vanish, crash the printer (MarkupError) or reach the terminal raw.
A command styles a line with `style=` or a `rich.text.Text`, never with markup in a string.
"""

from __future__ import annotations

import re
from typing import Any

from rich.console import Console
from rich.text import Text

#: C0 controls but newline and tab, DEL, C1 controls, and the bidirectional overrides and
#: isolates that reorder what a terminal shows.
_CONTROL = re.compile("[\x00-\x08\x0b-\x1f\x7f-\x9f\u200e\u200f\u202a-\u202e\u2066-\u2069]")


def printable(text: str) -> str:
    """`text` with each control character written as an escape (`\\x1b`, `\\u202e`)."""
    return _CONTROL.sub(lambda m: m[0].encode("unicode_escape").decode("ascii"), text)


def labelled(label: str, style: str, text: str) -> Text:
    """`label` in `style`, a space, then `text` as printable text ("error: …" in red)."""
    return Text.assemble((label, style), " ", printable(text))


class TextConsole(Console):
    """A rich Console whose strings (printed, or in a table's cells, title and caption) are text:
    no markup, no emoji codes, no highlighting, control characters escaped."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(markup=False, emoji=False, highlight=False, **kwargs)

    def render_str(self, text: str, **kwargs: Any) -> Text:
        kwargs.update(markup=False, emoji=False, highlight=False)
        return super().render_str(printable(text), **kwargs)


console = TextConsole()
err_console = TextConsole(stderr=True)
