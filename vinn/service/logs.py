"""The service's logs: JSON lines on stderr, and nothing else there."""
from __future__ import annotations

import json
import logging
import os
import sys
import threading
import warnings


class JsonFormatter(logging.Formatter):
    """Structured logs: one JSON object per line; a record's `fields` become its keys."""

    def format(self, r: logging.LogRecord) -> str:
        d = {"ts": round(r.created, 3), "level": r.levelname.lower(), "logger": r.name, "msg": r.getMessage(),
             **getattr(r, "fields", {})}
        if r.exc_info:
            d["exc"] = self.formatException(r.exc_info)
        return json.dumps(d, default=str)


def json_logging(level: str) -> None:
    """Everything the process writes to stderr as JSON lines: its own logs, uvicorn's,
    Python's warnings and uncaught exceptions (`vinn serve` keeps gRPC's C core quiet)."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(JsonFormatter())
    logging.basicConfig(level=level.upper(), handlers=[handler], force=True)
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        lg = logging.getLogger(name)
        lg.handlers.clear()
        lg.propagate = True
    logging.captureWarnings(True)
    warnings.simplefilter("default")
    sys.excepthook = lambda *exc: logging.getLogger("vinn").critical("uncaught exception", exc_info=exc)


def tracker_in_json() -> None:
    """Start multiprocessing's resource tracker with its stderr read into JSON log lines.

    The tracker is a process of its own that inherits fd 2 and warns in plain text (a
    killed clip worker leaves a semaphore for it to clean up); started here, its fd 2 is
    a pipe whose lines this process logs."""
    from multiprocessing import resource_tracker

    read, write = os.pipe()
    saved = os.dup(2)
    os.dup2(write, 2)
    try:
        resource_tracker.ensure_running()
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(write)
    log = logging.getLogger("vinn.multiprocessing")

    def relay() -> None:
        with os.fdopen(read, errors="replace") as f:
            for line in f:
                if line.strip():
                    log.warning(line.rstrip())
    threading.Thread(target=relay, daemon=True, name="vinn-tracker-log").start()
