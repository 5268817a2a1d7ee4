"""What a decode below the decoder pool's threshold costs at worst: the CPU of the decodes that run in
the server's own threads (declared work, pixels x JPEG scans, at most ``decode_inline_work``).

    python benchmarks/inline_decode_bound.py [--inline-work 8000000] [--repeats 5]

For each accepted format, the costliest variant we can write (noise content, so nothing compresses
away; every sample depth and channel count the format allows; progressive and interlaced where the
format has them) at the largest size whose declared work is at or below the threshold. Each is decoded
as the server decodes a frame for the default technique (``decode_for`` with RegionDrosoNet's need, in
this process's thread) and as a full-size upload (need None); the CPU time of this thread is
reported (medians and maxima: the machine is shared) with the file size and whether a frame of it
passes ``max_frame_bytes`` (8 MiB). Writes benchmarks/results/inline_decode_bound.json.
"""
from __future__ import annotations

import argparse
import io
import json
import math
import os
import time
from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from cpu_record import cpu_line, cpu_record  # noqa: E402
from service.decoding import is_heavy
from service.vpr.images import read_header
from service.vpr.images import decode_for
from service.vpr.techniques import make_technique

RESULTS = Path(__file__).resolve().parent / "results"
FRAME_BYTES = 8 << 20


def noise(h: int, w: int, c: int, dtype=np.uint8, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    top = 65535 if dtype == np.uint16 else 255
    shape = (h, w) if c == 1 else (h, w, c)
    return rng.integers(0, top + 1, shape, dtype=dtype)


def side(pixels: int, aspect: float = 4 / 3) -> tuple[int, int]:
    """(w, h), w / h ~ aspect, w * h <= pixels, both multiples of 16."""
    h = int(math.sqrt(pixels / aspect)) // 16 * 16
    w = int(pixels / h) // 16 * 16
    return w, h


def pil_bytes(img: Image.Image, fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    img.save(buf, fmt, **kw)
    return buf.getvalue()


def cv_bytes(ext: str, arr: np.ndarray, params: list[int] | None = None) -> bytes:
    ok, enc = cv2.imencode(ext, arr, params or [])
    assert ok, ext
    return enc.tobytes()


def variants(work: int) -> dict[str, bytes]:
    """name -> encoded bytes, each at the largest size whose declared work is <= ``work``."""
    out: dict[str, bytes] = {}
    w, h = side(work)
    rgb = noise(h, w, 3)
    out["jpeg baseline 4:4:4 q100 colour"] = pil_bytes(Image.fromarray(rgb), "JPEG", quality=100, subsampling=0)
    # progressive: libjpeg's default script (10 scans for colour); size chosen for pixels x scans <= work
    progressive = [cv2.IMWRITE_JPEG_QUALITY, 100, cv2.IMWRITE_JPEG_PROGRESSIVE, 1,
                   cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    scans = read_header(cv_bytes(".jpg", noise(64, 64, 3), progressive)).scans
    pw, ph = side(work // scans)
    out[f"jpeg progressive q100 colour ({scans} scans)"] = cv_bytes(".jpg", noise(ph, pw, 3), progressive)
    out["png 16-bit BGRA"] = cv_bytes(".png", noise(h, w, 4, np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    out["png 8-bit RGB interlaced"] = pil_bytes(Image.fromarray(rgb), "PNG", interlace=1, compress_level=1)
    out["tiff 16-bit BGRA LZW"] = cv_bytes(".tiff", noise(h, w, 4, np.uint16))
    out["tiff 8-bit RGB deflate"] = pil_bytes(Image.fromarray(rgb), "TIFF", compression="tiff_adobe_deflate")
    out["webp lossless colour"] = cv_bytes(".webp", rgb, [cv2.IMWRITE_WEBP_QUALITY, 101])
    out["webp lossy q100 colour"] = cv_bytes(".webp", rgb, [cv2.IMWRITE_WEBP_QUALITY, 100])
    out["bmp 24-bit"] = cv_bytes(".bmp", rgb)
    out["pnm P6 16-bit"] = cv_bytes(".ppm", noise(h, w, 3, np.uint16))
    return out


def thread_cpu_ms(fn, repeats: int) -> tuple[float, float]:
    fn()
    times = []
    for _ in range(repeats):
        c0 = time.thread_time()
        fn()
        times.append((time.thread_time() - c0) * 1e3)
    return float(np.median(times)), float(np.max(times))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--inline-work", type=int, default=8_000_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    need = make_technique("region_drosonet").input_spec()
    rows = []
    for name, data in variants(args.inline_work).items():
        header = read_header(data)
        inline = not is_heavy(data, args.inline_work)
        frame_med, frame_max = thread_cpu_ms(lambda: decode_for(data, {0: need}, max_pixels=4096 * 4096), args.repeats)
        full_med, full_max = thread_cpu_ms(lambda: decode_for(data, {0: None}, max_pixels=4096 * 4096), args.repeats)
        rows.append({"variant": name, "width": header.width, "height": header.height, "scans": header.scans,
                     "bits": header.bits, "channels": header.channels, "bytes": len(data),
                     "work": header.pixels * header.scans, "inline": inline, "frame_fits": len(data) <= FRAME_BYTES,
                     "frame_cpu_ms_median": frame_med, "frame_cpu_ms_max": frame_max,
                     "full_cpu_ms_median": full_med, "full_cpu_ms_max": full_max})
    cpu = cpu_record()
    result = {"machine": {"cpu": cpu["model"], "flags": cpu["flags"], "cores": os.cpu_count(),
                          "load_avg_1m": os.getloadavg()[0]},
              "inline_work": args.inline_work, "repeats": args.repeats, "rows": rows,
              "command": f"python benchmarks/inline_decode_bound.py --inline-work {args.inline_work} "
                         f"--repeats {args.repeats}"}
    RESULTS.mkdir(exist_ok=True)
    (RESULTS / "inline_decode_bound.json").write_text(json.dumps(result, indent=1))
    print(cpu_line())
    print(f"decodes at declared work <= {args.inline_work} (inline), thread CPU ms, load avg "
          f"{result['machine']['load_avg_1m']:.1f}")
    print(f"{'variant':40s} {'size':>11s} {'MB':>6s} {'frame?':>6s} {'inline':>6s} "
          f"{'frame med':>9s} {'max':>7s} {'full med':>9s} {'max':>7s}")
    for r in rows:
        print(f"{r['variant']:40s} {r['width']:5d}x{r['height']:<5d} {r['bytes'] / 2**20:6.1f} "
              f"{'yes' if r['frame_fits'] else 'no':>6s} {'yes' if r['inline'] else 'no':>6s} "
              f"{r['frame_cpu_ms_median']:9.1f} {r['frame_cpu_ms_max']:7.1f} {r['full_cpu_ms_median']:9.1f} "
              f"{r['full_cpu_ms_max']:7.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
