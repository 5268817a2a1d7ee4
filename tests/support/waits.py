"""Waiting for events, not for wall-clock margins.

A test waits for what it expects (a ready line, a job's status change, a file) and fails at once when
that can no longer come (the process exited, the job failed). Where a thing may just be slow, the
wait is bounded by *patience*: how long without any sign of progress (a new line, a changed progress
figure) the test accepts before calling it stuck. A busy machine makes things slower, not silent, so
a wait that sees progress never times out on load alone.

``VPRLOC_TEST_PATIENCE_S`` sets the patience (default 600 s).
"""
from __future__ import annotations

import os
import re
import subprocess
import threading
import time
from collections.abc import Callable
from queue import Empty, Queue
from typing import IO, Any, TypeVar

PATIENCE_ENV = "VPRLOC_TEST_PATIENCE_S"
T = TypeVar("T")


def patience_s() -> float:
    """Seconds without progress a wait accepts (``VPRLOC_TEST_PATIENCE_S``, default 600)."""
    return float(os.environ.get(PATIENCE_ENV) or 600)


def wait_for(predicate: Callable[[], T], what: str, *, progress: Callable[[], Any] | None = None,
             alive: Callable[[], bool] | None = None, patience: float | None = None,
             interval: float = 0.1) -> T:
    """Poll ``predicate`` until it returns something truthy and return that.

    Fails (AssertionError naming ``what``) when ``alive()`` turns false (the thing waited on is gone),
    or when ``patience`` seconds pass without ``progress()`` changing (its value is compared; without
    ``progress`` nothing counts as progress, so patience is then an outer bound).
    """
    limit = patience_s() if patience is None else patience
    last_change = time.monotonic()
    seen = progress() if progress is not None else None
    while True:
        result = predicate()
        if result:
            return result
        if alive is not None and not alive():
            result = predicate()  # it may have happened just before the end
            if result:
                return result
            raise AssertionError(f"{what}: what it waited on is gone")
        if progress is not None:
            now = progress()
            if now != seen:
                seen, last_change = now, time.monotonic()
        if time.monotonic() - last_change > limit:
            raise AssertionError(f"{what}: no progress in {limit:.0f} s ({PATIENCE_ENV})")
        time.sleep(interval)


class LineReader:
    """Every line of a stream, read in a thread (so a pipe never fills); ``wait_line`` waits for one."""

    def __init__(self, stream: IO[str]) -> None:
        self.lines: list[str] = []
        self._queue: Queue[str | None] = Queue()
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()
        self.closed = False

    def _read(self, stream: IO[str]) -> None:
        for line in stream:
            self._queue.put(line)
        self._queue.put(None)

    def wait_line(self, pattern: str, what: str, *, patience: float | None = None) -> re.Match[str]:
        """The first line from now on that matches ``pattern`` (re.search). Fails when the stream ends
        first, or after ``patience`` seconds without any new line."""
        limit = patience_s() if patience is None else patience
        while True:
            try:
                line = self._queue.get(timeout=limit)
            except Empty:
                raise AssertionError(f"{what}: no output in {limit:.0f} s ({PATIENCE_ENV}); last lines:\n"
                                     + "".join(self.lines[-20:])) from None
            if line is None:
                self.closed = True
                raise AssertionError(f"{what}: the output ended; last lines:\n" + "".join(self.lines[-30:]))
            self.lines.append(line)
            match = re.search(pattern, line)
            if match:
                return match

    def text(self) -> str:
        return "".join(self.lines)


def wait_ready_line(process: subprocess.Popen[str], what: str = "vprloc serve",
                    pattern: str = r"vprloc serving") -> tuple[LineReader, re.Match[str]]:
    """Wait for a server's ready line on its stdout (the event), failing when it exits first."""
    assert process.stdout is not None
    reader = LineReader(process.stdout)
    try:
        match = reader.wait_line(pattern, f"{what} did not come up")
    except AssertionError as error:
        raise AssertionError(f"{error}\n(exit code {process.poll()})") from None
    return reader, match
