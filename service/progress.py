"""Progress that informs without flooding: one bar per stage on a terminal, few lines elsewhere.

A long stage reports many times (a HOG fit once per reference, a training once per epoch). A
:class:`Throttle` decides which of those reports become a line: the first of a stage, the last
(``k/k`` or fraction 1), one whenever the stage's fraction crosses the next ``step`` (10 %) but
not more than one a second, and one after half a minute of silence. A stage is a message with its numbers blanked
(``"hog: 17/200 references"`` and ``"hog: 18/200 references"`` are one stage); its fraction is
the message's own ``k/n`` when it has one, else the fraction the caller gave. The exact rule is
:class:`Throttle`'s.

:class:`ProgressPrinter` is the command line's sink: on a terminal each counted stage is a tqdm bar
(``tqdm`` is a maintained library; its bar redraws in place), elsewhere the throttled lines go to
stderr with the elapsed time. The job worker keeps the same throttled lines in a job's log tail, so
a finished job's tail shows every stage instead of its last few hundred references.

Clocks are injected (``clock=``) so the throttling is tested without waiting.
"""
from __future__ import annotations

import re
import sys
import time
from collections.abc import Callable
from typing import TextIO

_COUNT = re.compile(r"(\d+)\s*/\s*(\d+)")
_NUMBER = re.compile(r"\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def stage_key(message: str) -> str:
    """What stays the same while a stage advances: the message up to its ``k/n`` count (the whole
    message when it has none) with every number replaced by ``#``."""
    match = _COUNT.search(message)
    return _NUMBER.sub("#", message[:match.end()] if match else message)


def count_of(message: str) -> tuple[int, int] | None:
    """The first ``k/n`` count of a message (n > 0), or None."""
    match = _COUNT.search(message)
    if match is None or int(match.group(2)) <= 0:
        return None
    return int(match.group(1)), int(match.group(2))


class Throttle:
    """Which progress reports deserve a line (see the module docstring).

    A stage's lines: its first report; its last (fraction 1, once); one when its fraction crosses a
    multiple of ``step`` if ``min_gap_s`` passed since its previous line (a fast stage prints only
    its first and last line); and, whatever the fraction, one after ``quiet_s`` without a line, so a
    slow stage shows it is alive. So a stage prints at most ``1 / step + 1`` lines plus one per
    ``quiet_s``.

    Args:
        step: the fraction between two step lines (0.1: every 10 %).
        min_gap_s: seconds at least between two step lines of a stage.
        quiet_s: seconds without a line after which a report gets one anyway.
        clock: monotonic seconds (tests pass a fake one).
    """

    def __init__(self, step: float = 0.1, min_gap_s: float = 1.0, quiet_s: float = 30.0,
                 clock: Callable[[], float] = time.monotonic):
        self.step, self.min_gap_s, self.quiet_s, self.clock = float(step), float(min_gap_s), float(quiet_s), clock
        self._stage: str | None = None
        self._last_at = 0.0
        self._last_bucket = -1
        self._finished = False

    def __call__(self, message: str, fraction: float | None = None) -> bool:
        """Whether ``message`` (at ``fraction`` of its stage, when it has no ``k/n``) gets a line."""
        key = stage_key(message)
        count = count_of(message)
        frac = count[0] / count[1] if count else fraction
        now = self.clock()
        if key != self._stage:
            self._stage, self._finished, self._last_bucket = key, False, -1
            return self._emit(now, frac)
        if frac is not None and frac >= 1.0:
            if self._finished:
                return False
            return self._emit(now, frac)
        if now - self._last_at >= self.quiet_s:
            return self._emit(now, frac)
        if frac is not None and self._bucket(frac) > self._last_bucket and now - self._last_at >= self.min_gap_s:
            return self._emit(now, frac)
        return False

    def _emit(self, now: float, frac: float | None) -> bool:
        self._last_at = now
        if frac is not None:
            self._last_bucket = max(self._last_bucket, self._bucket(frac))
            self._finished = self._finished or frac >= 1.0
        return True

    def _bucket(self, frac: float | None) -> int:
        if frac is None or self.step <= 0:
            return -1
        return int(min(max(frac, 0.0), 1.0) / self.step + 1e-9)


class ProgressPrinter:
    """``say(message)``: the command line's progress on ``stream`` (stderr).

    On a terminal a message with a ``k/n`` count drives a tqdm bar of its stage (one bar at a time,
    closed when another stage speaks); every other message is a line. Off a terminal (a pipe, a log
    file, CI) the :class:`Throttle` picks the lines. ``quiet`` prints nothing.
    """

    def __init__(self, quiet: bool = False, stream: TextIO | None = None, tty: bool | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.quiet = quiet
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(tty if tty is not None else getattr(self.stream, "isatty", lambda: False)())
        self.clock = clock
        self.t0 = clock()
        self.throttle = Throttle(clock=clock)
        self._bar = None
        self._bar_key: str | None = None

    def __call__(self, message: str, fraction: float | None = None) -> None:
        if self.quiet:
            return
        if self.tty:
            self._on_terminal(message)
        elif self.throttle(message, fraction):
            self.line(message)

    def line(self, message: str) -> None:
        """A line as it is, with the elapsed time (no throttling)."""
        if self.quiet:
            return
        text = f"[{self.clock() - self.t0:7.1f}s] {message}"
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def _on_terminal(self, message: str) -> None:
        count, match = count_of(message), _COUNT.search(message)
        if count is None or match is None:
            self.close()
            self.line(message)
            return
        key = stage_key(message)
        bar = self._bar
        if bar is None or key != self._bar_key:
            self.close()
            from tqdm import tqdm

            head = message[:match.start()].rstrip(" :")
            bar = self._bar = tqdm(total=count[1], desc=head or "progress", file=self.stream, leave=True,
                                   dynamic_ncols=True)
            self._bar_key = key
        bar.n = min(count[0], count[1])
        bar.set_postfix_str(message[match.end():].strip(), refresh=False)
        bar.refresh()
        if count[0] >= count[1]:
            self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar, self._bar_key = None, None

