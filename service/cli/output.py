"""What the verbs print: progress on stderr, tables, times, sizes and distances as text, JSON files."""
from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path


def Reporter(quiet: bool = False):
    """Progress on stderr: a tqdm bar per stage on a terminal, throttled lines elsewhere
    (:class:`service.progress.ProgressPrinter`)."""
    from ..progress import ProgressPrinter

    return ProgressPrinter(quiet)


def table(header: Sequence[str], rows: Sequence[Sequence[str]], empty: str | None = None, out=None) -> None:
    """``rows`` under ``header`` in aligned columns; ``empty`` (when given) instead of a header without rows."""
    if not rows and empty is not None:
        print(empty, file=out)
        return
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    for row in (header, *rows):
        print("  ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip(), file=out)


def when(text: str | None) -> str:
    """An ISO time as ``YYYY-MM-DD HH:MM:SSZ`` (UTC), or ``-``."""
    if not text:
        return "-"
    from datetime import datetime, timezone

    return datetime.fromisoformat(text).astimezone(timezone.utc).strftime("%Y-%m-%d %H:%M:%SZ")


def size(n: int | None) -> str:
    """Bytes as ``812 B``, ``3.4 KB``, ... or ``-``."""
    if not n:
        return "-"
    value = float(n)
    for unit in ("B", "KB", "MB"):
        if value < 1024:
            return f"{value:.0f} {unit}" if unit == "B" else f"{value:.1f} {unit}"
        value /= 1024
    return f"{value:.1f} GB"


def metres(value) -> str:
    """A distance as ``12.3 m``, ``inf`` or ``-``."""
    return "-" if value is None else ("inf" if math.isinf(value) else f"{value:.1f} m")


def poses_note(version: dict) -> str:
    """``, places with poses (xyz in map)`` for a version whose places have poses, else ``""``."""
    poses = version.get("poses")
    if not poses:
        return ""
    where = f" in {poses['frame_id']}" if poses.get("frame_id") and poses.get("kind") == "xyz" else ""
    return f", places with poses ({poses['kind']}{where})"


def write_json(path: str, doc) -> None:
    """``doc`` as indented JSON at ``path`` (its folder made)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(doc, indent=1))
