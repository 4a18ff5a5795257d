"""What the command line keeps out of the terminal: the traceback of an unexpected error, and the
error records (with their tracebacks) of failed flow and task runs, in one log file per run under the
user's state folder (``$XDG_STATE_HOME/bimlabel/logs``, else ``~/.local/state/bimlabel/logs``).

The terminal gets one line per error, naming that file when it holds more. The file is created only
when there is something to write, and only the newest KEEP_LOGS files are kept. Records still reach
Prefect's API (the UI shows them): only the console handler is filtered.
"""

from __future__ import annotations

import logging
import os
import sys
import time
import traceback
from pathlib import Path

KEEP_LOGS = 20


def log_folder() -> Path:
    base = Path(os.environ.get("XDG_STATE_HOME") or Path.home() / ".local" / "state")
    return base / "bimlabel" / "logs"


def one_line(exc: BaseException) -> str:
    """The exception's message on one line (its lines joined), or its type's name."""
    text = " ".join(part.strip() for part in str(exc).splitlines() if part.strip())
    return text or type(exc).__name__


class RunLog:
    """The log file of one command's run (not created until written)."""

    def __init__(self, command: str) -> None:
        stamp = time.strftime("%Y%m%dT%H%M%S")
        self.path = log_folder() / f"{command}-{stamp}-{os.getpid()}.log"
        self._handler: logging.FileHandler | None = None

    def _file_handler(self) -> logging.FileHandler:
        if self._handler is None:
            self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            self._handler = logging.FileHandler(self.path, delay=True, encoding="utf-8")
            self._handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        return self._handler

    def divert_run_errors(self) -> None:
        """From now on, ERROR records of Prefect's loggers go to this file instead of the terminal.
        Call it once Prefect has configured its logging (after ``from prefect import flow``)."""
        diverted = _DivertErrors(self._file_handler())
        for handler in logging.getLogger().handlers:
            if isinstance(handler, logging.StreamHandler) and not isinstance(handler, logging.FileHandler):
                handler.addFilter(diverted)

    def write_traceback(self, exc: BaseException) -> Path:
        """The exception's traceback appended to the file; the file's path."""
        text = "".join(traceback.format_exception(exc))
        self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
        with open(self.path, "a", encoding="utf-8") as fh:
            fh.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} bimlabel {' '.join(sys.argv[1:])}\n{text}")
        self._prune()
        return self.path

    def hint(self) -> str:
        """' (details in PATH)' when the file holds something, else ''."""
        if self._handler is not None:
            self._handler.flush()
        if self.path.is_file() and self.path.stat().st_size:
            self._prune()
            return f" (details in {self.path})"
        return ""

    def _prune(self) -> None:
        logs = sorted(self.path.parent.glob("*.log"), key=lambda p: p.stat().st_mtime)
        for old in logs[:-KEEP_LOGS]:
            if old != self.path:
                old.unlink(missing_ok=True)


class _DivertErrors(logging.Filter):
    """A console handler's filter: ERROR records of Prefect's loggers go to `target` instead."""

    def __init__(self, target: logging.Handler) -> None:
        super().__init__()
        self.target = target

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.ERROR and record.name.startswith("prefect"):
            self.target.handle(record)
            return False
        return True
