"""Dataset layouts: traversal folders on disk and a synthetic route (thesis ch. 2.1.6, "Benchmark
Datasets": two traversals of one environment, one as the reference map, the other as queries).

A *traversal* is a folder of images, one per place, in route order = filename order (e.g. Nordland's
``images-00010.png`` ..., corridor's ``0000000.jpg`` ...). `load_traversal` decodes every file with
OpenCV (``cv2.imdecode`` on the file's bytes, via `images.decode_image`) to grayscale or BGR uint8 and
names the file in every error: empty, truncated, corrupt or not an image at all. (Truncation is
detected by OpenCV's decoders, which in the pinned OpenCV 4.x report a truncated PNG, JPEG, BMP, TIFF
or PNM as undecodable; ``tests/vpr/test_datasets.py`` checks each format.)

`synthetic_route` draws a route procedurally so the demo and fast tests need no downloaded data: a
side-looking camera moves along a street whose buildings, trees, poles, skyline and road markings
are drawn once onto a long panorama; place i sees the window starting at ``i * step`` (step = a fifth
of the image width), so neighbouring places overlap and look alike while distant places differ. The
query traversal sees the same street at dusk in autumn: darker and colour-shifted, lit windows, other
foliage colours, and per frame a small shift, blur, sensor noise and now and then a passing vehicle.
Everything is deterministic from the seed. Measured on 200 places, seeds 0 to 4: SAD on 64x32
patch-normalised frames reaches R@1 0.37 to 0.56 at tolerance 1 (chance: 0.015). With daylight
queries (same shifts, blur, noise and vehicles) it reaches 0.975 to 0.995: the dusk-and-autumn
appearance change, combined with the shifts, is what makes the route hard. ``tests/vpr/test_datasets.py``
keeps seed 0 in range.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from os import PathLike
from pathlib import Path

import cv2
import numpy as np

from .images import EncodedImages, ImageError, ImageInput, check_image, declared_size, decode_image

SUPPORTED_EXTENSIONS = (".png", ".jpg", ".jpeg", ".webp", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
"""Image file extensions a traversal folder may hold (case-insensitive); other files are ignored."""

NAME_DIGITS = 5
"""Minimum number of digits of the zero-padded index in `write_traversal`'s file names."""


def list_images(folder: str | PathLike[str]) -> list[Path]:
    """The image files of a traversal folder, sorted by file name.

    Raises FileNotFoundError / NotADirectoryError when the folder is missing / not a folder and
    ValueError when it holds no image file; each message names the folder.
    """
    path = Path(folder)
    if not path.exists():
        raise FileNotFoundError(f"{path}: traversal folder not found")
    if not path.is_dir():
        raise NotADirectoryError(f"{path}: not a folder")
    files = sorted(
        (p for p in path.iterdir() if p.suffix.lower() in SUPPORTED_EXTENSIONS and p.is_file()),
        key=lambda p: p.name,
    )
    if not files:
        raise ValueError(
            f"{path}: no image files (expected {', '.join(SUPPORTED_EXTENSIONS)})"
        )
    return files


def load_traversal(folder: str | PathLike[str], need: ImageInput | None = None) -> tuple[list[str], list[np.ndarray]]:
    """File names and decoded images of a traversal, in filename order: as stored (grayscale or BGR
    uint8) or, with a technique's ``need`` (its ``input_spec()``), as that technique reads them in
    serving and training (the one decoder, :func:`service.vpr.images.decode_image`).

    Raises ValueError naming the file when a file is empty, truncated, corrupt or not an image.
    """
    names: list[str] = []
    images: list[np.ndarray] = []
    for file in list_images(folder):
        try:
            data = file.read_bytes()
        except OSError as err:
            raise ValueError(f"{file}: cannot read ({err.strerror})") from err
        images.append(decode_image(data, what=str(file), need=need))
        names.append(file.name)
    return names, images


def read_traversal(folder: str | PathLike[str]) -> tuple[list[str], EncodedImages]:
    """File names and the encoded images of a traversal, in filename order, every header checked
    (:func:`service.vpr.images.declared_size`); each technique decodes them with its own need
    (:meth:`EncodedImages.decoded`). Raises ValueError naming an unreadable file."""
    items: list[tuple[str, bytes]] = []
    for file in list_images(folder):
        try:
            data = file.read_bytes()
        except OSError as err:
            raise ValueError(f"{file}: cannot read ({err.strerror})") from err
        if not data:
            raise ImageError(f"{file}: empty file")
        declared_size(data, what=str(file))
        items.append((str(file), data))
    return [Path(name).name for name, _ in items], EncodedImages(items)


def write_traversal(
    folder: str | PathLike[str], images: Sequence[np.ndarray], prefix: str = ""
) -> list[Path]:
    """Write images as ``<prefix><index>.png`` (index zero-padded, so filename order = route order).

    The folder is created if needed. A traversal is a whole folder, so a folder that already holds
    images is refused (FileExistsError) rather than mixed with them.
    """
    if not images:
        raise ValueError("no images to write")
    if Path(prefix).name != prefix:
        raise ValueError(f"prefix must be a plain file-name prefix, got {prefix!r}")
    checked = [check_image(image, f"image {i}") for i, image in enumerate(images)]
    path = Path(folder)
    path.mkdir(parents=True, exist_ok=True)
    existing = [p for p in path.iterdir() if p.suffix.lower() in SUPPORTED_EXTENSIONS]
    if existing:
        raise FileExistsError(
            f"{path}: already holds {len(existing)} image file(s), e.g. {existing[0].name}; "
            "write a traversal into an empty folder"
        )
    digits = max(NAME_DIGITS, len(str(len(images) - 1)))
    written = []
    for i, image in enumerate(checked):
        ok, encoded = cv2.imencode(".png", image)
        if not ok:
            raise ImageError(f"image {i}: PNG encoding failed")
        file = path / f"{prefix}{i:0{digits}d}.png"
        file.write_bytes(encoded.tobytes())
        written.append(file)
    return written


# ---------------------------------------------------------------- synthetic route

NOISE_STD = 6.0  # grey levels, query frames


@dataclass(frozen=True)
class _Condition:
    """How one traversal sees the street (BGR colours, 0..255)."""

    sky_top: tuple[int, int, int]
    sky_bottom: tuple[int, int, int]
    foliage: tuple[tuple[int, int, int], ...]
    window_dark: tuple[int, int, int]
    window_lit: tuple[int, int, int]
    lit_share: float  # share of windows lit


_DAY = _Condition(
    sky_top=(225, 170, 110),
    sky_bottom=(245, 225, 205),
    foliage=((40, 120, 40), (60, 150, 70), (30, 100, 60)),
    window_dark=(90, 70, 50),
    window_lit=(150, 220, 240),
    lit_share=0.05,
)
_DUSK_AUTUMN = _Condition(
    sky_top=(110, 60, 50),
    sky_bottom=(120, 140, 220),
    foliage=((30, 110, 190), (20, 70, 150), (40, 140, 200)),
    window_dark=(60, 45, 35),
    window_lit=(110, 210, 255),
    lit_share=0.25,
)


@dataclass(frozen=True)
class _Building:
    x0: int
    width: int
    top: float  # roof height as a share of the horizon height (1 = top of the image)
    colour: tuple[int, int, int]
    window: tuple[int, int]  # window width, height in pixels
    gap: tuple[int, int]  # spacing between windows (x, y)


@dataclass(frozen=True)
class _Tree:
    x: int
    radius: int
    trunk: int  # trunk height in pixels
    shade: int  # index into the condition's foliage colours


@dataclass(frozen=True)
class _Street:
    """Geometry shared by both traversals; only the condition (and per-frame effects) differ."""

    width: int
    height: int
    horizon: np.ndarray  # (width,) horizon row of every panorama column
    buildings: tuple[_Building, ...]
    trees: tuple[_Tree, ...]
    poles: tuple[int, ...]
    dash_period: int
    window_seed: int


def synthetic_route(
    n_places: int, seed: int, size: tuple[int, int] = (160, 120)
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Reference and query traversals (lists of BGR uint8 images of ``size`` = (width, height)) of
    one procedurally drawn street; query i shows place i under a changed appearance.
    """
    if n_places < 1:
        raise ValueError(f"n_places must be at least 1, got {n_places}")
    width, height = size
    if width < 32 or height < 24:
        raise ValueError(f"size must be at least 32x24, got {width}x{height}")
    layout_rng, query_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    step = width // 5
    margin = step  # room for the query's horizontal shifts at both ends
    street = _lay_out_street(layout_rng, (n_places - 1) * step + width + 2 * margin, height)
    day = _render(street, _DAY)
    dusk = _render(street, _DUSK_AUTUMN)
    references = [day[:, margin + i * step : margin + i * step + width].copy() for i in range(n_places)]
    queries = [
        _query_view(dusk, margin + i * step, width, step, query_rng) for i in range(n_places)
    ]
    return references, queries


def _lay_out_street(rng: np.random.Generator, width: int, height: int) -> _Street:
    # Horizon: smooth random hills, interpolated between knots 60 px apart.
    knots = np.arange(0, width + 60, 60)
    horizon = np.interp(np.arange(width), knots, height * rng.uniform(0.5, 0.62, knots.size))
    buildings: list[_Building] = []
    trees: list[_Tree] = []
    x = 0
    while x < width:
        kind = rng.choice(3, p=[0.55, 0.3, 0.15])  # building, tree, empty lot
        if kind == 0:
            w = int(rng.integers(22, 75))
            buildings.append(
                _Building(
                    x0=x,
                    width=w,
                    top=float(rng.uniform(0.35, 1.0)),
                    colour=_random_colour(rng, 60, 220),
                    window=(int(rng.integers(3, 8)), int(rng.integers(4, 9))),
                    gap=(int(rng.integers(3, 9)), int(rng.integers(4, 10))),
                )
            )
            x += w + int(rng.integers(0, 6))
        elif kind == 1:
            r = int(rng.integers(8, 22))
            trees.append(
                _Tree(x=x + r, radius=r, trunk=int(rng.integers(8, 25)), shade=int(rng.integers(3)))
            )
            x += 2 * r + int(rng.integers(0, 8))
        else:
            x += int(rng.integers(10, 40))
    poles = tuple(int(p) for p in np.cumsum(rng.integers(40, 140, width // 40 + 1)) if p < width)
    return _Street(
        width=width,
        height=height,
        horizon=horizon.astype(np.int32),
        buildings=tuple(buildings),
        trees=tuple(trees),
        poles=poles,
        dash_period=int(rng.integers(18, 30)),
        window_seed=int(rng.integers(2**31)),
    )


def _random_colour(rng: np.random.Generator, low: int, high: int) -> tuple[int, int, int]:
    b, g, r = (int(c) for c in rng.integers(low, high, 3))
    return b, g, r


def _render(street: _Street, condition: _Condition) -> np.ndarray:
    """The whole street panorama, (height, width, 3) BGR uint8, as one traversal sees it."""
    h, w = street.height, street.width
    rows = np.linspace(0.0, 1.0, h)[:, None]
    sky = (1 - rows) * np.array(condition.sky_top) + rows * np.array(condition.sky_bottom)
    canvas = np.broadcast_to(sky[:, None, :], (h, w, 3)).astype(np.uint8).copy()
    ground = np.arange(h)[:, None] >= street.horizon[None, :]
    canvas[ground] = (95, 105, 100)
    road_top = int(0.85 * h)
    canvas[road_top:] = (70, 70, 72)
    dashes = (np.arange(w) % street.dash_period) < street.dash_period // 2
    canvas[int(0.92 * h) : int(0.92 * h) + 2, dashes] = (200, 200, 200)
    # Lit windows are drawn from one fixed stream, so every traversal lights the same share per
    # building regardless of drawing order.
    lit_rng = np.random.default_rng(street.window_seed)
    for b in street.buildings:
        base = int(street.horizon[min(b.x0, w - 1)])
        top = int(base * (1.0 - b.top))
        x1 = min(b.x0 + b.width, w)
        cv2.rectangle(canvas, (b.x0, top), (x1 - 1, road_top - 1), b.colour, thickness=-1)
        (ww, wh), (gx, gy) = b.window, b.gap
        for wy in range(top + gy, road_top - wh - gy, wh + gy):
            for wx in range(b.x0 + gx, x1 - ww - gx, ww + gx):
                lit = lit_rng.random() < condition.lit_share
                colour = condition.window_lit if lit else condition.window_dark
                cv2.rectangle(canvas, (wx, wy), (wx + ww - 1, wy + wh - 1), colour, thickness=-1)
    for x in street.poles:
        cv2.line(canvas, (x, int(0.2 * h)), (x, road_top), (40, 40, 45), thickness=2)
    for t in street.trees:
        foot = road_top
        cv2.rectangle(canvas, (t.x - 2, foot - t.trunk), (t.x + 2, foot), (30, 50, 70), thickness=-1)
        centre = (t.x, foot - t.trunk - t.radius + 3)
        cv2.circle(canvas, centre, t.radius, condition.foliage[t.shade], thickness=-1)
    return canvas


def _query_view(
    panorama: np.ndarray, x0: int, width: int, step: int, rng: np.random.Generator
) -> np.ndarray:
    """Place at panorama column x0, seen again: shifted, re-exposed, blurred, noisy, maybe occluded."""
    h = panorama.shape[0]
    max_shift = (step * 3) // 20  # 15% of a place: at most 4 px of a 160-px frame
    dx = int(rng.integers(-max_shift, max_shift + 1))
    view: np.ndarray = panorama[:, x0 + dx : x0 + dx + width].astype(np.float32)
    dy = int(rng.integers(-2, 3))
    view = np.roll(view, dy, axis=0)
    if rng.random() < 0.15:  # a passing vehicle
        vw = int(rng.integers(width // 4, width // 2))
        vx = int(rng.integers(0, width - vw))
        view[int(0.7 * h) : int(0.95 * h), vx : vx + vw] = _random_colour(rng, 20, 230)
    gain = rng.uniform(0.75, 1.1)
    view = view * gain + rng.uniform(-15, 15)
    sigma = rng.uniform(0.6, 1.6)
    view = cv2.GaussianBlur(view, (0, 0), sigma)
    # Sensor noise of standard deviation 6 grey levels; uniform, as it is several times cheaper to
    # draw than Gaussian noise and looks the same after rounding.
    view += NOISE_STD * np.sqrt(12.0) * (rng.random(view.shape, dtype=np.float32) - 0.5)
    return np.clip(view, 0, 255).astype(np.uint8)
