"""Legal-looking images that cost far more to decode than their size or their declared pixels say
(issue 22, cases 1 and 2 and the 16-bit PNG), made here byte by byte (shared by
``tests/security/test_hostile_decoding.py`` and ``benchmarks/hostile_decoding.py``).

- :func:`tiff_tiled`: a TIFF whose first IFD declares a small image (16x16) but one huge tile
  (TileWidth x TileLength, e.g. 16000x16000), deflate-compressed zeros: libtiff allocates the whole
  tile before OpenCV finds nothing to crop. :func:`tiff_stripped`: the same lie with RowsPerStrip.
- :func:`jpeg_many_scans`: a valid progressive JPEG (SOF2) of a flat image with a spectral-selection /
  successive-approximation scan script of ``scans`` scans: every AC coefficient alone (Ss = Se = k),
  first at Al = 13 and then refined bit by bit (T.81 G.1.1.1.1), one component per scan. The entropy
  data of a flat image is a few end-of-band runs per scan (EOBRUN, G.1.2.2), so 1000 scans of a
  4096x4096 image take ~70 KB, and the decoder walks every block in every scan.
- :func:`png16`: a 16-bit RGBA PNG of a flat image (4096x4096: ~130 KB).
"""
from __future__ import annotations

import struct
import zlib

import cv2
import numpy as np

# ----------------------------------------------------------------------------- TIFF


def _deflated_zeros(n: int) -> bytes:
    comp = zlib.compressobj(9)
    chunk = bytes(1 << 20)
    parts = []
    for _ in range(n >> 20):
        parts.append(comp.compress(chunk))
    parts.append(comp.compress(bytes(n & ((1 << 20) - 1))))
    parts.append(comp.flush())
    return b"".join(parts)


def _tiff(width: int, height: int, samples: int, bits: int, layout: dict[int, int | tuple], blocks: list[bytes],
          offsets_tag: int, counts_tag: int) -> bytes:
    """A little-endian baseline TIFF: one IFD, deflate (8), chunky, the given tiling/strip tags."""
    data = bytearray(b"II*\x00" + struct.pack("<I", 0))
    offsets = []
    for block in blocks:
        offsets.append(len(data))
        data += block
    if len(data) % 2:
        data += b"\x00"
    extra = bytearray()  # out-of-line values, after the IFD
    tags: dict[int, tuple[int, list[int]]] = {  # tag -> (type, values); type 3 SHORT, 4 LONG
        256: (4, [width]), 257: (4, [height]), 258: (3, [bits] * samples), 259: (3, [8]),
        262: (3, [2 if samples >= 3 else 1]), 277: (3, [samples]), 284: (3, [1]),
        offsets_tag: (4, offsets), counts_tag: (4, [len(b) for b in blocks]),
    }
    if samples in (2, 4):
        tags[338] = (3, [2])  # ExtraSamples: unassociated alpha
    for tag, value in layout.items():
        tags[tag] = (4, [value] if isinstance(value, int) else list(value))
    ifd_at = len(data)
    n = len(tags)
    extra_at = ifd_at + 2 + 12 * n + 4
    entries = bytearray()
    for tag in sorted(tags):
        kind, values = tags[tag]
        fmt = "<H" if kind == 3 else "<I"
        packed = b"".join(struct.pack(fmt, v) for v in values)
        if len(packed) <= 4:
            entries += struct.pack("<HHI", tag, kind, len(values)) + packed.ljust(4, b"\x00")
        else:
            entries += struct.pack("<HHII", tag, kind, len(values), extra_at + len(extra))
            extra += packed
    data += struct.pack("<H", n) + entries + b"\x00\x00\x00\x00" + extra
    data[4:8] = struct.pack("<I", ifd_at)
    return bytes(data)


def tiff_tiled(width: int = 16, height: int = 16, tile: tuple[int, int] = (16000, 16000), samples: int = 1,
               bits: int = 8) -> bytes:
    """A ``width`` x ``height`` TIFF stored as tiles of ``tile`` (one per tile position), each a
    deflated block of zeros that inflates to the whole tile."""
    tw, th = tile
    across, down = -(-width // tw), -(-height // th)
    block = _deflated_zeros(tw * th * samples * bits // 8)
    return _tiff(width, height, samples, bits, {322: tw, 323: th}, [block] * (across * down), 324, 325)


def tiff_stripped(width: int = 16, height: int = 16, rows_per_strip: int = 16000, samples: int = 1,
                  bits: int = 8, inflates_to_rows: int | None = None) -> bytes:
    """A TIFF of one strip with RowsPerStrip ``rows_per_strip``, whose data inflates to
    ``inflates_to_rows`` rows of the image's width (default: the strip's own declared rows)."""
    rows = inflates_to_rows or rows_per_strip
    block = _deflated_zeros(width * rows * samples * bits // 8)
    strips = -(-height // rows_per_strip)
    return _tiff(width, height, samples, bits, {278: rows_per_strip}, [block] * strips, 273, 279)


# ----------------------------------------------------------------------------- JPEG


class _Bits:
    def __init__(self) -> None:
        self.out = bytearray()
        self.acc = 0
        self.n = 0

    def put(self, value: int, length: int) -> None:
        for i in range(length - 1, -1, -1):
            self.acc = (self.acc << 1) | ((value >> i) & 1)
            self.n += 1
            if self.n == 8:
                self.out.append(self.acc)
                if self.acc == 0xFF:
                    self.out.append(0)  # byte stuffing (T.81 F.1.2.3)
                self.acc, self.n = 0, 0

    def flush(self) -> bytes:
        if self.n:
            self.put((1 << (8 - self.n)) - 1, 8 - self.n)  # pad with 1 bits
        return bytes(self.out)


def _segment(marker: int, body: bytes) -> bytes:
    return struct.pack(">BBH", 0xFF, marker, len(body) + 2) + body


def _dht(table_class: int, ident: int, symbols: list[int], length: int) -> tuple[bytes, dict[int, int]]:
    """A Huffman table giving every symbol a code of ``length`` bits (canonical order)."""
    counts = [0] * 16
    counts[length - 1] = len(symbols)
    body = bytes([(table_class << 4) | ident, *counts, *symbols])
    return _segment(0xC4, body), {s: i for i, s in enumerate(symbols)}


def jpeg_many_scans(width: int = 4096, height: int = 4096, scans: int = 1000, components: int = 3) -> bytes:
    """A flat (mid-grey) progressive JPEG with ``scans`` scans (see the module docstring); at most
    ``components`` * (1 + 63 * 14) scans are possible, one DC scan per component first."""
    blocks_x, blocks_y = -(-width // 8), -(-height // 8)
    nblocks = blocks_x * blocks_y
    limit = components * (1 + 63 * 14)
    if scans > limit:
        raise ValueError(f"at most {limit} scans for {components} components")
    out = bytearray(b"\xff\xd8")
    out += _segment(0xE0, b"JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00")
    out += _segment(0xDB, bytes([0]) + bytes([1] * 64))  # quantisation table 0, all ones
    sof = struct.pack(">BHHB", 8, height, width, components)
    for c in range(components):
        sof += bytes([c + 1, 0x11, 0])  # no subsampling, table 0
    out += _segment(0xC2, sof)
    dc_seg, dc_codes = _dht(0, 0, [0], 1)  # DC: only category 0 (the value is the mean: 0 after level shift)
    eob_symbols = [r << 4 for r in range(15)]  # EOBr, r = 0..14
    ac_seg, ac_codes = _dht(1, 0, eob_symbols, 4)
    out += dc_seg + ac_seg
    script: list[tuple[int, int, int, int, int]] = []  # (component, Ss, Se, Ah, Al)
    for c in range(components):
        script.append((c, 0, 0, 0, 0))
    for k in range(1, 64):
        for c in range(components):
            script.append((c, k, k, 0, 13))
            for al in range(12, -1, -1):
                script.append((c, k, k, al + 1, al))
    order = script[:components] + sorted(script[components:], key=lambda s: (s[4] != 13, s[1], -s[4]))
    for c, ss, se, ah, al in order[:scans]:
        out += _segment(0xDA, bytes([1, c + 1, 0x00, ss, se, (ah << 4) | al]))
        bits = _Bits()
        if ss == 0:  # DC first scan: a zero difference for every block
            for _ in range(nblocks):
                bits.put(dc_codes[0], 1)
        else:  # AC (first or refinement) scan of all-zero coefficients: end-of-band runs
            left = nblocks
            while left:
                run = min(left, 32767)
                r = run.bit_length() - 1
                bits.put(ac_codes[r << 4], 4)
                bits.put(run - (1 << r), r)
                left -= run
        out += bits.flush()
    out += b"\xff\xd9"
    return bytes(out)


# ----------------------------------------------------------------------------- PNG


def png16(width: int = 4096, height: int = 4096, channels: int = 4) -> bytes:
    """A flat 16-bit PNG (4 channels: RGBA) of ``width`` x ``height``."""
    image = np.full((height, width, channels) if channels > 1 else (height, width), 0x8000, np.uint16)
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    assert ok
    return buf.tobytes()
