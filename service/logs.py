"""Structured logs: one JSON object per line, with the robot, session and map ids when a record has them."""
from __future__ import annotations

import json
import logging
import time

CONTEXT_FIELDS = ("robot_id", "session_id", "map_id", "map_version", "frames", "dropped", "job_id")


class JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        doc = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)) + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for key in CONTEXT_FIELDS:
            if hasattr(record, key):
                doc[key] = getattr(record, key)
        if record.exc_info:
            doc["error"] = self.formatException(record.exc_info)
        return json.dumps(doc)


def configure(level: int = logging.INFO) -> None:
    handler = logging.StreamHandler()
    handler.setFormatter(JsonFormatter())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)


class Throttle:
    """At most one log record per kind every ``interval_s`` seconds; the ones held back are counted
    and their number rides on the next record let through ("... (37 more since)"), so an attacker who
    makes a line per request writes a line per interval instead (tracebacks included)."""

    def __init__(self, interval_s: float = 10.0, clock=time.monotonic):
        import threading

        self.interval_s = float(interval_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._last: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def allow(self, kind: str) -> int | None:
        """None: hold this record back; else how many of its kind were held back since the last one."""
        now = self._clock()
        with self._lock:
            last = self._last.get(kind)
            if last is not None and now - last < self.interval_s:
                self._held[kind] = self._held.get(kind, 0) + 1
                return None
            if len(self._last) > 1024:  # kinds are few; never let a caller grow this without bound
                self._last.clear()
            self._last[kind] = now
            return self._held.pop(kind, 0)

    def log(self, logger: logging.Logger, level: int, kind: str, msg: str, *args, **kwargs) -> bool:
        """``logger.log(level, msg, *args)`` unless a record of ``kind`` went out within the interval."""
        held = self.allow(kind)
        if held is None:
            return False
        if held:
            msg = f"{msg} ({held} more since the last such line)"
        logger.log(level, msg, *args, **kwargs)
        return True
