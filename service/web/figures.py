"""What the dashboard draws itself (the API does not offer it): reference thumbnails, the training-loss
plot (SVG) and a CSV export of an evaluation's metrics."""
from __future__ import annotations

import csv
import io
import math
import re

import cv2

from ..vpr.images import decode_image

LOSS_LINE = re.compile(r"\]\s*(\S+?): .*?epoch (\d+)/(\d+) loss ([-+0-9.eE]+|nan|inf)")


def make_thumbnail(store, name: str, version: int, index: int, width: int = 160) -> bytes | None:
    """A JPEG of reference ``index`` of a map version, ``width`` pixels wide (None past the end)."""
    paths = store.reference_paths(name, version)
    if not 0 <= index < len(paths):
        return None
    image = decode_image(paths[index].read_bytes(), what=str(paths[index]))
    h, w = image.shape[:2]
    if w > width:
        image = cv2.resize(image, (width, max(1, round(h * width / w))), interpolation=cv2.INTER_AREA)
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 80])
    return data.tobytes() if ok else None


def loss_curves(job: dict) -> dict[str, list[tuple[int, float]]]:
    """Training loss per technique as ``(epoch, loss)``: from the job's result when it records one
    (``result.loss_history`` or ``result.techniques[t].loss_history``), else parsed from its log tail
    (which holds the last 8000 characters of the log, so a long log may show only the last epochs)."""
    if job.get("kind") != "train" or job.get("status") != "succeeded":
        return {}
    result = job.get("result") or {}
    curves: dict[str, list[tuple[int, float]]] = {}
    if isinstance(result.get("loss_history"), list):
        curves["loss"] = [(i + 1, float(x)) for i, x in enumerate(result["loss_history"])]
    for name, tech in (result.get("techniques") or {}).items():
        if isinstance(tech, dict) and isinstance(tech.get("loss_history"), list):
            curves[name] = [(i + 1, float(x)) for i, x in enumerate(tech["loss_history"])]
    if curves:
        return curves
    by_stage: dict[str, dict[int, float]] = {}
    for match in LOSS_LINE.finditer(job.get("log_tail") or ""):
        stage, epoch, _, loss = match.groups()
        by_stage.setdefault(stage.split(":")[-1], {})[int(epoch)] = float(loss)
    return {stage: sorted(points.items()) for stage, points in by_stage.items() if len(points) >= 2}


def svg_plot(curves: dict[str, list[tuple[int, float]]], width: int = 640, height: int = 280) -> str:
    """A small line plot (SVG) of loss against epoch, one line per technique."""
    colors = ("#1f5fa8", "#b3471d", "#2e7d32", "#6a3d9a", "#8a6d00")
    left, right, top, bottom = 56, 16, 16, 36
    values = [v for c in curves.values() for _, v in c if math.isfinite(v)]
    lo, hi = (min(values), max(values)) if values else (0.0, 1.0)
    if hi - lo < 1e-12:
        hi = lo + 1.0
    first = min(e for c in curves.values() for e, _ in c)
    last = max(e for c in curves.values() for e, _ in c)
    pw, ph = width - left - right, height - top - bottom

    def x(epoch: int) -> float:
        return left + pw * ((epoch - first) / max(last - first, 1))

    def y(v: float) -> float:
        return top + ph * (1 - (v - lo) / (hi - lo))

    font = 'font-family="sans-serif" font-size="11" fill="#1b1f24"'
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {width} {height}" width="{width}" '
           f'height="{height}" role="img" aria-label="training loss per epoch">',
           f'<rect x="0" y="0" width="{width}" height="{height}" fill="#fff"/>',
           f'<line x1="{left}" y1="{top + ph}" x2="{left + pw}" y2="{top + ph}" stroke="#333"/>',
           f'<line x1="{left}" y1="{top}" x2="{left}" y2="{top + ph}" stroke="#333"/>',
           f'<text x="12" y="{top + ph / 2:.0f}" {font} transform="rotate(-90 12 {top + ph / 2:.0f})" '
           f'text-anchor="middle">loss</text>']
    for frac in (0, 0.5, 1):
        v = lo + (hi - lo) * frac
        out.append(f'<text x="{left - 6}" y="{y(v) + 4:.1f}" {font} text-anchor="end">{v:.3g}</text>')
    out.append(f'<text x="{left}" y="{height - 10}" {font}>epoch {first}</text>')
    out.append(f'<text x="{left + pw}" y="{height - 10}" {font} text-anchor="end">epoch {last}</text>')
    for k, (name, curve) in enumerate(curves.items()):
        color = colors[k % len(colors)]
        points = " ".join(f"{x(e):.1f},{y(v):.1f}" for e, v in curve if math.isfinite(v))
        out.append(f'<polyline fill="none" stroke="{color}" stroke-width="2" points="{points}"/>')
        out.append(f'<text x="{left + pw - 4}" y="{top + 14 + 14 * k}" font-family="sans-serif" font-size="12" '
                   f'text-anchor="end" fill="{color}">{_xml(name)}</text>')
    out.append("</svg>")
    return "".join(out)


def _xml(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def results_csv(results: dict) -> str:
    """One row per method: the scalar metrics (the per-query arrays stay in the JSON)."""
    methods = results.get("methods") or {}
    keys: list[str] = []
    for metrics in methods.values():
        for key, value in metrics.items():
            if key != "per_query" and not isinstance(value, (dict, list)) and key not in keys:
                keys.append(key)
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["method", *keys])
    for name, metrics in methods.items():
        writer.writerow([name, *("" if metrics.get(k) is None else metrics.get(k) for k in keys)])
    return buffer.getvalue()
