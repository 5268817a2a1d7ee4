"""Which frames of a recording are kept: ``--every 0.5s`` (time) or ``--every 2m`` (distance along the poses).

A camera records far more frames than a map needs places. :func:`parse_every` reads the spacing;
:class:`Sampler` keeps the first frame, then each frame at least that far (in seconds since, or in
metres travelled since, along the pose track) from the last one kept. A frame exactly one spacing
on is kept (a tolerance of 1e-6 of the spacing absorbs float rounding of regular stamps).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from .errors import RecordingError

_EVERY = re.compile(r"^\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(ms|s|m|km)\s*$")
_SCALE = {"ms": ("s", 1e-3), "s": ("s", 1.0), "m": ("m", 1.0), "km": ("m", 1e3)}


@dataclass(frozen=True)
class Every:
    """A spacing between kept frames: ``value`` seconds (``unit="s"``) or metres (``unit="m"``)."""

    value: float
    unit: Literal["s", "m"]

    def __str__(self) -> str:
        return f"{self.value:g}{self.unit}"

    @property
    def needs_poses(self) -> bool:
        return self.unit == "m"


def parse_every(text: str | Every | None) -> Every | None:
    """``"0.5s"``, ``"500ms"``, ``"2m"``, ``"0.1km"`` -> :class:`Every`; None/empty -> None (every frame)."""
    if text is None or isinstance(text, Every):
        return text
    if not str(text).strip():
        return None
    m = _EVERY.match(str(text))
    if not m:
        raise RecordingError(f"--every {str(text)[:40]!r}: give a spacing with its unit, e.g. 0.5s, 500ms or 2m")
    unit, scale = _SCALE[m.group(2)]
    value = float(m.group(1)) * scale
    if not value > 0:
        raise RecordingError(f"--every {text}: the spacing must be positive")
    return Every(value, unit)  # type: ignore[arg-type]


class Sampler:
    """Decides, frame by frame in time order, which frames to keep (all of them without ``every``)."""

    def __init__(self, every: Every | None) -> None:
        self.every = every
        self._last: float | None = None

    def keep(self, seconds: float, metres: float | None = None) -> bool:
        """Whether the frame at ``seconds`` (and ``metres`` along the track, for a distance spacing) is kept."""
        if self.every is None:
            return True
        here = seconds if self.every.unit == "s" else metres
        if here is None:
            raise RecordingError(f"--every {self.every}: a spacing in metres needs a pose topic")
        if self._last is not None and here - self._last < self.every.value * (1 - 1e-6):
            return False
        self._last = here
        return True
