"""The CLI's log: what a command reports while it works (the round pipeline's messages, the
trainer's progress), through Python's `logging`, on stderr and, with --log-file, in a file.

Tables, worklists and --json are the commands' output, on stdout; this is the running commentary
beside it.  On a terminal a line reads as the command says it ("round 1: scored 40 of 80 scans",
warnings in yellow).  Anywhere else (cron, a pipe) and in the log file, every line starts with its
UTC time, its level and, where the command works on a campaign, the campaign and round:

    2026-12-22T13:05:00Z INFO lab/round-2: round 2: trained on 45 materials for 2400 of 2400 steps

The loggers are the package's (`umat_al.cli` for the commands, `umat_al.train` for the trainer);
`configure` sets their level and handlers anew for each command: -v adds debug lines, -q keeps
stderr to warnings and errors (the log file still gets every line, so that cron mails only
problems while the file keeps the whole run).  Error lines are the commands' own
(`_common.user_errors`: one `error: …` line, its exit code); they are copied into the log file,
stamped, and never printed twice.
"""

from __future__ import annotations

import logging
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from rich.text import Text

from umat_al.cli._console import err_console, printable

#: The loggers the CLI configures: every logger of the package is below it.
ROOT = "umat_al"
log = logging.getLogger("umat_al.cli")

_STYLES = {logging.DEBUG: "dim", logging.WARNING: "yellow", logging.ERROR: "red"}
#: How a pipeline message names the round it is about: "round 2: …", "warning: round 2's model …",
#: "campaign lab round 2: …"; after "round 1 done; round 2 starts at 40%" the lines are round 2's.
_ROUND = re.compile(r"^(?:warning: )?(?:campaign \S+ )?round (\d+)\b")
_STARTS = re.compile(r"\bround (\d+) starts\b")


class LogFileError(Exception):
    """The --log-file cannot be opened for appending (the CLI: one line, exit code 74)."""


@dataclass
class Where:
    """What the lines are about: a campaign and its round (either may be unknown)."""

    campaign: str | None = None
    round: int | None = None

    def __str__(self) -> str:
        if self.campaign is None:
            return "" if self.round is None else f"round-{self.round}"
        return self.campaign if self.round is None else f"{self.campaign}/round-{self.round}"

    def follow(self, line: str) -> None:
        """Move to the round a pipeline `line` is about: the one it names first."""
        found = _ROUND.match(line)
        if found:
            self.round = int(found[1])

    def move_on(self, line: str) -> None:
        """After `line`: move to the round it says starts ("round 1 done; round 2 starts at 40%")."""
        found = _STARTS.search(line)
        if found:
            self.round = int(found[1])


#: What the current command works on; lines logged without a `where` of their own (the trainer's)
#: are about it.  Reset by `configure`, so one command's campaign never names another's lines.
_current = Where()


def situate(campaign: str | None, round: int | None = None) -> Where:
    """Say which campaign and round the command's lines are about from now on; returns that Where,
    which a PipelineLog moves from round to round."""
    global _current
    _current = Where(campaign, round)
    return _current


class PipelineLog(logging.LoggerAdapter):
    """The lines of the round pipeline (its jobs' messages, `Step.log`) as log records: a line
    that starts with `warning:` at WARNING, any other at INFO, each about the campaign's round
    it names (`Where.follow`)."""

    def __init__(self, where: Where):
        super().__init__(log, {})
        self.where = where

    def process(self, msg, kwargs):
        kwargs["extra"] = {**(kwargs.get("extra") or {}), "where": str(self.where)}
        return msg, kwargs

    def line(self, text: str) -> None:
        self.where.follow(text)
        self.log(logging.WARNING if text.startswith("warning:") else logging.INFO, text)
        self.where.move_on(text)


def stamp(created: float) -> str:
    """A record's time as ISO 8601 UTC, to the second: 2026-12-22T13:05:00Z."""
    return datetime.fromtimestamp(created, timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


class StampedFormatter(logging.Formatter):
    """`TIME LEVEL WHERE: message`, every line of a multi-line message prefixed alike; control
    characters escaped (the messages quote codes and paths from users' files)."""

    def format(self, record: logging.LogRecord) -> str:
        where = getattr(record, "where", None)
        where = str(_current) if where is None else where
        prefix = f"{stamp(record.created)} {record.levelname}" + (f" {where}:" if where else "")
        text = record.getMessage()
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        return "\n".join(f"{prefix} {printable(line)}" for line in text.split("\n"))


class StderrHandler(logging.Handler):
    """The lines on the stderr of the moment (a test runner swaps it): on a terminal as the
    command says them, styled by level; elsewhere stamped.  Records marked `file_only` (the
    error lines the command prints itself) are left to the log file."""

    def __init__(self) -> None:
        super().__init__()
        self.stamped = StampedFormatter()

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(record, "file_only", False):
            return
        try:
            stream = sys.stderr
            if stream.isatty():
                err_console.print(Text(printable(record.getMessage()), style=_STYLES.get(record.levelno, "")),
                                  soft_wrap=True)
            else:
                stream.write(self.stamped.format(record) + "\n")
                stream.flush()
        except Exception:
            self.handleError(record)


@dataclass
class Settings:
    """The logging options of a command line: -q, -v, --log-file (global or after the command)."""

    quiet: bool = False
    verbose: bool = False
    log_file: Path | None = None

    @property
    def level(self) -> int:
        """The loggers' level: -v debug, else info (the log file gets every info line, -q or not)."""
        return logging.DEBUG if self.verbose else logging.INFO

    @property
    def stderr_level(self) -> int:
        """What reaches stderr: with -q warnings and errors only."""
        return logging.WARNING if self.quiet else logging.NOTSET


_installed: list[logging.Handler] = []
_settings = Settings()


def configure(settings: Settings) -> None:
    """Install the CLI's handlers on the package's loggers (dropping those of an earlier command
    in this process) at the level `settings` asks for, and forget the earlier command's campaign.

    The loggers stop propagating to the root logger: whatever else configured it (a migration's
    logging setup), each line is printed once.  Raises LogFileError where the log file cannot be
    opened, before the command does anything."""
    global _settings
    situate(None)
    _settings = settings
    logger = logging.getLogger(ROOT)
    for old in _installed:
        logger.removeHandler(old)
        old.close()
    _installed.clear()
    logger.setLevel(settings.level)
    logger.propagate = False
    stderr = StderrHandler()
    stderr.setLevel(settings.stderr_level)
    _install(logger, stderr)
    if settings.log_file is not None:
        _install(logger, _file_handler(settings.log_file))


def _install(logger: logging.Logger, handler: logging.Handler) -> None:
    logger.addHandler(handler)
    _installed.append(handler)


def _file_handler(path: Path) -> logging.FileHandler:
    """A handler appending stamped lines to `path` (its folders created), opened now."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        handler = logging.FileHandler(path, mode="a", encoding="utf-8")
    except OSError as e:
        why = e.strerror.lower() if e.strerror else str(e)
        raise LogFileError(f"{path}: cannot append to this log file ({why}); give a --log-file "
                           f"in a folder this user can write") from None
    handler.setFormatter(StampedFormatter())
    return handler


def training_progress() -> bool | Callable[[dict], None]:
    """What a command passes as the trainer's `progress` (umat_al.train): a bar on a terminal or
    lines elsewhere; with -q no bar, and lines only where a log file takes them (a callable makes
    the trainer log lines whatever stderr is)."""
    if not _settings.quiet:
        return True
    return (lambda _record: None) if _settings.log_file is not None else False


def record_error(message: str) -> None:
    """Copy the `error: …` line a command prints into the log file (not to stderr again)."""
    log.error("error: %s", message, extra={"file_only": True})
