"""What the dashboard draws itself (the API does not offer it): reference thumbnails, the training-loss
plot (SVG), a CSV export of an evaluation's metrics, and a map's trajectory (inline SVG) with the robots'
estimated positions on it."""
from __future__ import annotations

import csv
import io
import math
import re
from html import escape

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


# ------------------------------------------------------------------------------------ trajectories

EARTH_RADIUS_M = 6_371_008.8  # as service.vpr.poses
ROBOT_COLORS = ("#b3471d", "#6a3d9a", "#2e7d32", "#8a6d00", "#1f5fa8")


def _plane(poses: dict) -> tuple[list[tuple[float, float]], dict[str, float]]:
    """The places' positions in metres on a plane: x, y of xyz poses; geographic ones projected
    equirectangularly about their mean (east, north), which at a map's scale is within a fraction of
    a percent. Returns the points and the projection's parameters (for the page's script)."""
    rows = poses.get("position") or []
    if poses.get("kind") != "geo":
        return [(float(r[0]), float(r[1])) for r in rows], {"geo": 0.0, "lat0": 0.0, "lon0": 0.0, "cos": 1.0}
    lat0 = sum(r[0] for r in rows) / max(len(rows), 1)
    lon0 = sum(r[1] for r in rows) / max(len(rows), 1)
    cos, k = math.cos(math.radians(lat0)), math.pi / 180 * EARTH_RADIUS_M
    return ([((r[1] - lon0) * cos * k, (r[0] - lat0) * k) for r in rows],
            {"geo": 1.0, "lat0": lat0, "lon0": lon0, "cos": cos})


def pose_point(pose: dict, projection: dict[str, float]) -> tuple[float, float]:
    """A pose dict on the plane of :func:`_plane`."""
    if "latitude" in pose:
        k = math.pi / 180 * EARTH_RADIUS_M
        return ((pose["longitude"] - projection["lon0"]) * projection["cos"] * k,
                (pose["latitude"] - projection["lat0"]) * k)
    return float(pose["position"]["x"]), float(pose["position"]["y"])


def _scale_bar(span_m: float) -> float:
    """A round length (1, 2 or 5 x 10^k metres) of about a fifth of ``span_m``."""
    target = max(span_m / 5, 1e-3)
    base = 10 ** math.floor(math.log10(target))
    return next(m * base for m in (5, 2, 1) if m * base <= target * 1.0001) if target >= base else base


def trajectory_svg(poses: dict, map_name: str, version: int, robots: list[dict] | None = None,
                   width: int = 640, height: int = 360, max_points: int = 2000) -> str:
    """The places' trajectory as an inline SVG (a line through the places in route order, the first
    and last marked), with a marker per robot at its estimated position (``robots``: ``{"robot_id",
    "pose", "reliable"}``). The ``data-*`` attributes give the page's script the projection
    (world metres -> SVG units), so it moves the robots' markers as their answers arrive."""
    points, projection = _plane(poses)
    n = len(points)
    pad = 28
    xs, ys = [p[0] for p in points] or [0.0], [p[1] for p in points] or [0.0]
    min_x, max_x, min_y, max_y = min(xs), max(xs), min(ys), max(ys)
    span_x, span_y = max(max_x - min_x, 1e-6), max(max_y - min_y, 1e-6)
    # as tall as the route needs (a straight route gets a low strip, not a tall empty box)
    height = int(min(height, max(150, 2 * pad + 18 + 24 + (width - 2 * pad) * span_y / span_x)))
    k = min((width - 2 * pad) / span_x, (height - 2 * pad - 18) / span_y)
    ox = pad + ((width - 2 * pad) - k * (max_x - min_x)) / 2
    oy = pad + ((height - 2 * pad - 18) - k * (max_y - min_y)) / 2

    def svg_xy(x: float, y: float) -> tuple[float, float]:
        return ox + k * (x - min_x), oy + k * (max_y - y)

    step = max(1, math.ceil(n / max_points))
    shown = [svg_xy(*p) for p in points[::step]] + ([svg_xy(*points[-1])] if n and (n - 1) % step else [])
    frame = poses.get("frame_id") or "?"
    where = "latitude/longitude (east, north in metres)" if projection["geo"] else f"x, y in metres, frame {frame}"
    label = f"trajectory of the {n} places of map {map_name} v{version} ({where})"
    font = 'font-family="sans-serif" font-size="11" fill="#1b1f24"'
    attrs = " ".join(f'data-{key}="{value:.10g}"' for key, value in
                     {"k": k, "minx": min_x, "maxy": max_y, "ox": ox, "oy": oy, **projection}.items())
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" class="trajectory" viewBox="0 0 {width} {height}" '
           f'width="{width}" height="{height}" role="img" aria-label="{escape(label)}" data-trajectory '
           f'data-map="{escape(map_name)}" data-version="{int(version)}" {attrs}>',
           f'<title>{escape(label)}</title>',
           f'<rect x="0" y="0" width="{width}" height="{height}" fill="#fff" stroke="#d0d5db"/>']
    if shown:
        out.append('<polyline class="places" fill="none" stroke="#1f5fa8" stroke-width="2" stroke-linejoin="round" '
                   f'points="{" ".join(f"{x:.1f},{y:.1f}" for x, y in shown)}"/>')
        (x0, y0), (x1, y1) = shown[0], shown[-1]
        out.append(f'<circle cx="{x0:.1f}" cy="{y0:.1f}" r="5" fill="#2e7d32"><title>place 0 (start)</title></circle>')
        out.append(f'<circle cx="{x1:.1f}" cy="{y1:.1f}" r="5" fill="#fff" stroke="#1f5fa8" stroke-width="2">'
                   f'<title>place {n - 1} (end)</title></circle>')
        out.append(f'<text x="{x0 + 8:.1f}" y="{y0 - 8:.1f}" {font}>start</text>')
    bar = _scale_bar(max(span_x, span_y))
    bar_px = bar * k
    text = f"{bar:g} m" if bar >= 1 else f"{bar * 100:g} cm"
    out.append(f'<line x1="{pad}" y1="{height - 14}" x2="{pad + bar_px:.1f}" y2="{height - 14}" stroke="#333" '
               f'stroke-width="2"/><text x="{pad + bar_px + 6:.1f}" y="{height - 10}" {font}>{text}</text>')
    out.append(f'<text x="{width - 8}" y="{height - 10}" {font} text-anchor="end">{escape(where)}</text>')
    out.append('<g class="robots">')
    for i, robot in enumerate(robots or []):
        out.append(robot_marker(robot, svg_xy(*pose_point(robot["pose"], projection)), i))
    out.append("</g></svg>")
    return "".join(out)


def robot_marker(robot: dict, at: tuple[float, float], index: int) -> str:
    """One robot's marker (the page's script draws the same shape)."""
    color = ROBOT_COLORS[index % len(ROBOT_COLORS)]
    x, y = at
    rid = escape(str(robot["robot_id"]))
    state = "" if robot.get("reliable") else " (not yet reliable)"
    return (f'<g class="robot" data-robot="{rid}"><circle cx="{x:.1f}" cy="{y:.1f}" r="7" fill="{color}" '
            f'fill-opacity="{1.0 if robot.get("reliable") else 0.45}" stroke="#fff" stroke-width="2">'
            f'<title>{rid}{state}</title></circle><text x="{x:.1f}" y="{y - 11:.1f}" text-anchor="middle" '
            f'font-family="sans-serif" font-size="12" font-weight="bold" fill="{color}" stroke="#fff" '
            f'stroke-width="3" paint-order="stroke">{rid}</text></g>')
