"""Method strings, as the CLI and the serving layer name a sequence method.

Grammar (whitespace is ignored, keys are case-insensitive)::

    spec     := technique | kind "(" techniques [";" options] ")"
    kind     := "sic" | "seqslam" | "music" | "a_music" | "mpf"
    options  := key "=" value { ("," | ";") key "=" value }

Examples: ``hog`` (single frame, no sequence layer), ``sic(hog)``, ``sic(hog;K=200;F=20;W=1)``,
``seqslam(sad)``, ``music(hog,cohog,calc,netvlad;rule=theta)``,
``a_music(hog,cohog,calc,netvlad;budget_ms=50)``, ``a_music(hog,sad;preset=thesis)``,
``mpf(hog,sad)``. Without a preset a method has its constructor's defaults, the one parameter set
chosen on the tuning block; ``preset=thesis`` (sic, music, a_music) is the thesis's parameters,
rules, error and confidence (``music.PRESETS`` / ``a_music.PRESETS``); keys given explicitly
override the preset. ``preset=tuned`` is a deprecated alias of the defaults.

:func:`parse` returns a :class:`MethodSpec` (kind, techniques, params); :func:`check` refuses
parameters out of range for a map's size without building anything; :func:`build` turns it into
the online object. Unknown kinds, unknown or ill-typed parameters, and wrong technique counts raise
``ValueError`` with a message naming the problem and what is allowed.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

from .a_music import ERRORS, SELECT_HISTORIES, AMuSIC
from .a_music import PRESETS as A_MUSIC_PRESETS
from .base import SingleFrame
from .mpf import MPF
from .music import CONFIDENCES, RELIABILITY_RULES, RULES, MuSIC
from .music import PRESETS as MUSIC_PRESETS
from .seqslam import DEFAULT_VMAX, DEFAULT_VMIN, DEFAULT_VSTEP
from .seqslam import SeqSLAM
from .sic import CLIPS, DIRECTIONS, SIC

_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")
_CALL = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\((.*)\)$", re.S)


def _bool(text: str) -> bool:
    t = text.lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise ValueError(f"expected a boolean (true/false), got {text!r}")


def _choice(options) -> Callable[[str], str]:
    def parse(text: str) -> str:
        if text not in options:
            raise ValueError(f"expected one of {list(options)}, got {text!r}")
        return text
    return parse


def _positive_int(text: str) -> int:
    v = int(text)
    if v < 0:
        raise ValueError(f"expected an integer >= 0, got {text!r}")
    return v


_SIC_KEYS: dict[str, Callable[[str], Any]] = {
    "k": _positive_int, "f": _positive_int, "w": _positive_int, "refine": _bool,
    "directions": _choice(DIRECTIONS), "confidence": _choice(CONFIDENCES),
    "reliable_rule": _choice(RELIABILITY_RULES), "reliable_threshold": float,
    "reliable_tol": _positive_int, "reliable_frames": _positive_int,
    "preset": _choice(tuple(MUSIC_PRESETS)), "rule": _choice(RULES), "candidates": _positive_int,
    "clip": _choice(CLIPS), "predict": _bool,
}
_KEYS: dict[str, dict[str, Callable[[str], Any]]] = {
    "single": {},
    "sic": _SIC_KEYS,
    "music": _SIC_KEYS,
    "a_music": {**_SIC_KEYS, "e": float, "p": float, "budget_ms": float, "select_frames": _positive_int,
                "error": _choice(ERRORS), "select_history": _choice(SELECT_HISTORIES),
                "preset": _choice(tuple(A_MUSIC_PRESETS))},
    "seqslam": {"ds": _positive_int, "vmin": float, "vmax": float, "vstep": float,
                "enhance_window": _positive_int, "match_window": _positive_int},
    "mpf": {"seq_len": _positive_int, "max_jump": _positive_int, "match_window": _positive_int},
}
_ONE_TECHNIQUE = ("single", "sic", "seqslam")
#: The sequence methods, each wrapping techniques: ``kind(technique, ...; key=value ...)``.
KINDS = tuple(k for k in _KEYS if k != "single")
#: The sequence methods that wrap exactly one technique.
ONE_TECHNIQUE_KINDS = tuple(k for k in KINDS if k in _ONE_TECHNIQUE)


@dataclass(frozen=True)
class MethodSpec:
    kind: str
    techniques: tuple[str, ...]
    params: Mapping[str, Any] = field(default_factory=dict)

    def __str__(self) -> str:
        if self.kind == "single":
            return self.techniques[0]
        opts = ";".join(f"{k}={v}" for k, v in self.params.items())
        return f"{self.kind}({','.join(self.techniques)}{';' + opts if opts else ''})"


def split_methods(text: str) -> list[str]:
    """A comma-separated list of method strings, split at top-level commas only: ``a,music(b,c),d``
    gives ``["a", "music(b,c)", "d"]``; ``ValueError`` for unbalanced parentheses, an empty list or
    a method listed twice."""
    out: list[str] = []
    cur: list[str] = []
    depth = 0
    for ch in text:
        if ch == "(":
            depth += 1
        elif ch == ")":
            depth -= 1
            if depth < 0:
                raise ValueError(f"unbalanced ')' in '{text}'")
        if ch == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
        else:
            cur.append(ch)
    if depth != 0:
        raise ValueError(f"unbalanced '(' in '{text}'")
    out.append("".join(cur).strip())
    methods = [m for m in out if m]
    if not methods:
        raise ValueError("no method given")
    if len(set(methods)) != len(methods):
        raise ValueError(f"a method is listed twice: '{text}'")
    return methods


def parse(text: str) -> MethodSpec:
    """Parse a method string (see the module docstring); ``ValueError`` on any problem."""
    if not isinstance(text, str):
        raise ValueError(f"method spec must be a string, got {type(text).__name__}")
    s = re.sub(r"\s+", "", text)
    if not s:
        raise ValueError("empty method spec")
    if "(" not in s and ")" not in s:
        if not _NAME.match(s):
            raise ValueError(f"bad technique name {text!r} (letters, digits, '_', '-', '.')")
        if s.lower() in KINDS:
            raise ValueError(f"{s!r} is a method: write {s}(technique, ...)")
        return MethodSpec("single", (s,), {})
    m = _CALL.match(s)
    if not m:
        raise ValueError(f"cannot parse method spec {text!r}: expected kind(t1,t2,...;key=value)")
    kind = m.group(1).lower().replace("-", "_")
    if kind == "amusic":
        kind = "a_music"
    if kind not in KINDS:
        raise ValueError(f"unknown method {m.group(1)!r}; known methods: {', '.join(KINDS)}")
    body = m.group(2)
    tech_part, _, opt_part = body.partition(";")
    techniques = tuple(t for t in tech_part.split(",")) if tech_part else ()
    if not techniques or any(not t for t in techniques):
        raise ValueError(f"{kind}(...) needs technique names separated by commas, got {tech_part!r}")
    for t in techniques:
        if not _NAME.match(t):
            raise ValueError(f"bad technique name {t!r} in {text!r}")
    if len(set(techniques)) != len(techniques):
        raise ValueError(f"duplicate technique in {text!r}")
    if kind in _ONE_TECHNIQUE and len(techniques) != 1:
        raise ValueError(f"{kind}(...) takes exactly one technique, got {len(techniques)}")
    allowed = _KEYS[kind]
    params: dict[str, Any] = {}
    for item in re.split(r"[;,]", opt_part) if opt_part else []:
        if not item:
            continue
        key, eq, value = item.partition("=")
        key = key.lower()
        if not eq or not key or not value:
            raise ValueError(f"bad option {item!r} in {text!r}: expected key=value")
        if key not in allowed:
            raise ValueError(f"unknown parameter {key!r} for {kind}; allowed: {', '.join(sorted(allowed)) or 'none'}")
        if key in params:
            raise ValueError(f"parameter {key!r} given twice in {text!r}")
        try:
            params[key] = allowed[key](value)
        except ValueError as exc:
            raise ValueError(f"bad value for {key} in {text!r}: {exc}") from None
    return MethodSpec(kind, techniques, params)


#: Longest window of query frames a method may keep (SIC's F, SeqSLAM's ds, MPF's seq_len, ...): a
#: method's state grows with window x map size (SeqSLAM keeps ds x N doubles per robot).
MAX_WINDOW = 1000
#: Most places SIC may keep per stored frame (``candidates``; its state is F+1 x this per technique).
MAX_CANDIDATES = 100_000
#: Most velocities SeqSLAM may search ((vmax - vmin) / vstep + 1).
MAX_VELOCITIES = 1000
_PLACES = "places"  # an upper bound that is the map's number of places (K, W and other counts of places)
# key -> (low, high, low included, high included)
_SIC_RANGES: dict[str, tuple] = {
    "k": (1, _PLACES, True, True), "f": (0, MAX_WINDOW, True, True), "w": (0, _PLACES, True, True),
    "reliable_tol": (0, _PLACES, True, True), "reliable_frames": (1, MAX_WINDOW, True, True),
    "reliable_threshold": (-math.inf, math.inf, False, False),
    "candidates": (0, MAX_CANDIDATES, True, True),
}
_RANGES: dict[str, dict[str, tuple]] = {
    "single": {},
    "sic": _SIC_RANGES,
    "music": _SIC_RANGES,
    "a_music": {**_SIC_RANGES, "f": (1, MAX_WINDOW, True, True), "e": (0.0, 1.0, False, True),
                "p": (0.0, 1.0, False, False), "budget_ms": (0.0, 60_000.0, False, True),
                "select_frames": (1, MAX_WINDOW, True, True)},
    "seqslam": {"ds": (1, MAX_WINDOW, True, True), "vmin": (0.0, 100.0, False, True),
                "vmax": (0.0, 100.0, False, True), "vstep": (0.0, 100.0, False, True),
                "enhance_window": (1, _PLACES, True, True), "match_window": (0, _PLACES, True, True)},
    "mpf": {"seq_len": (1, MAX_WINDOW, True, True), "max_jump": (0, _PLACES, True, True),
            "match_window": (0, _PLACES, True, True)},
}


def _show(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def check(spec: MethodSpec | str, n_places: int) -> MethodSpec:
    """Refuse a method whose parameters are out of range for a map of ``n_places`` places, without
    building it: K (or another count of places) above the map's size, a window of frames above
    :data:`MAX_WINDOW`, a budget <= 0, E outside (0, 1], P outside (0, 1), a number that is not
    finite, a SeqSLAM velocity range that is empty or too finely stepped. Only the parameters the
    spec gives are checked (a preset's values suit any map: K is clamped to the map). Returns the
    parsed spec; ``ValueError`` naming the parameter, its value and the allowed range."""
    if isinstance(spec, str):
        spec = parse(spec)
    ranges = _RANGES[spec.kind]
    for key, value in spec.params.items():
        if key not in ranges:
            continue  # a choice (rule, preset, ...), checked by parse
        low, high, low_in, high_in = ranges[key]
        per_map = high == _PLACES
        high = n_places if per_map else high
        ok = (math.isfinite(value) and (value >= low if low_in else value > low)
              and (value <= high if high_in else value < high))
        if not ok:
            span = f"{'[' if low_in else '('}{_show(low)}, {_show(high)}{']' if high_in else ')'}"
            where = f" for a map of {n_places} places" if per_map else ""
            raise ValueError(f"{spec}: {key}={_show(value)} is out of range {span}{where}")
    if spec.kind == "seqslam":
        vmin = spec.params.get("vmin", DEFAULT_VMIN)
        vmax = spec.params.get("vmax", DEFAULT_VMAX)
        vstep = spec.params.get("vstep", DEFAULT_VSTEP)
        if vmin > vmax:
            raise ValueError(f"{spec}: vmin={_show(vmin)} is above vmax={_show(vmax)}")
        if (vmax - vmin) / vstep + 1 > MAX_VELOCITIES:
            raise ValueError(f"{spec}: (vmax - vmin) / vstep + 1 is above {MAX_VELOCITIES} velocities")
    return spec


def build(spec: MethodSpec | str, n_places: int, costs: Mapping[str, float] | None = None):
    """The online method object for ``spec`` over a map of ``n_places`` places.

    ``costs`` (technique -> ms) is used by A-MuSIC's latency budget; other methods ignore it.
    Invalid parameter values (e.g. E outside (0, 1]) raise ``ValueError`` from the constructor.
    """
    if isinstance(spec, str):
        spec = parse(spec)
    kw = dict(spec.params)
    preset = kw.pop("preset", None)
    if preset is not None:  # a preset first, explicit keys override it
        base = dict((A_MUSIC_PRESETS if spec.kind == "a_music" else MUSIC_PRESETS)[preset])
        kw = {**base, **kw}
    t = spec.techniques
    if spec.kind == "single":
        return SingleFrame(t[0], n_places)
    if spec.kind == "sic":
        return SIC(t[0], n_places, **kw)
    if spec.kind == "music":
        return MuSIC(t, n_places, **kw)
    if spec.kind == "a_music":
        c = {k: v for k, v in (costs or {}).items() if k in t}
        return AMuSIC(t, n_places, costs=c or None, **kw)
    if spec.kind == "seqslam":
        return SeqSLAM(t[0], n_places, **kw)
    if spec.kind == "mpf":
        return MPF(t, n_places, **kw)
    raise ValueError(f"unknown method kind {spec.kind!r}")
