"""What this CPU can do, read once, and which kernel each DrosoNet operation runs on it.

Every path of an operation gives the same answers (the inference paths bit-identical, being exact
integer arithmetic; the training paths the same accuracy), so the choice is about speed only. The rules
(measured on an AMD EPYC Zen 3 with AVX2 only, the rented-server case; ``benchmarks/kernel_paths.py``):

- ``train`` (the two GEMMs of each training step, thesis ch. 3.2.1): ``bf16`` where the CPU multiplies
  bf16 natively (``avx512_bf16`` or ``amx_bf16``), else ``fp32``. Emulated bf16 is ~17x slower than
  fp32 here: one (82, 1000, 192) x (82, 192, 1000) bmm took 12.3 s in bf16 against 0.71 s in fp32.
- ``projection`` (the batch's x H): ``gather`` everywhere, the compiled sparse sums of
  :mod:`service.vpr._batch_kernels` (205 of 2048 pixels per unit). The dense GEMM paths multiply all
  2048: ``int_mm`` (torch._int_mm of (x - 128) H) needs VNNI to be fast, ``fp32`` is exact
  (sums <= 205 * 255 < 2**24) but still 10x the work.
- ``logits`` (the batch's Wq O): ``int_mm`` where int8 GEMMs are native (``avx512_vnni``, ``amx_int8``),
  else ``gather`` (the sums of the ~96 active int8 rows). Without VNNI, torch._int_mm took 12.6 ms
  for 64 x 192 x 1000 against 0.52 ms for the same product in fp32; ``fp32`` is exact here
  (|Wq O| <= 192 * 127 < 2**24).

``VPRLOC_KERNELS`` overrides the choice, e.g. ``VPRLOC_KERNELS=logits=fp32,train=fp32``; :func:`forced`
does so for a block of code (tests run every path on every machine this way).
"""
from __future__ import annotations

import contextlib
import logging
import os
import platform
import threading
from dataclasses import dataclass
from typing import Iterator

#: the operations and their paths; the first path of each runs on every CPU
PATHS: dict[str, tuple[str, ...]] = {
    "train": ("fp32", "bf16"),
    "projection": ("gather", "int_mm", "fp32"),
    "logits": ("gather", "int_mm", "fp32"),
}
#: the CPU flags that decide a path (as /proc/cpuinfo names them), reported with every figure
FLAGS = ("avx2", "fma", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_tile", "amx_bf16", "amx_int8")
ENV = "VPRLOC_KERNELS"

_log = logging.getLogger(__name__)
_lock = threading.Lock()
_chosen: dict[str, str] | None = None
_forced: dict[str, str] = {}


@dataclass(frozen=True)
class CpuInfo:
    model: str
    flags: frozenset[str]  # of FLAGS, those the CPU has
    torch_capability: str  # torch.backends.cpu.get_cpu_capability(): the vector ISA of torch's kernels
    cores: int

    def has(self, *flags: str) -> bool:
        """Whether the CPU has any of ``flags``."""
        return any(f in self.flags for f in flags)

    def to_dict(self) -> dict:
        return {"model": self.model, "flags": [f for f in FLAGS if f in self.flags],
                "torch_capability": self.torch_capability, "cores": self.cores}


def _read_cpuinfo(path: str = "/proc/cpuinfo") -> tuple[str, set[str]]:
    model, flags = "", set[str]()
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                key = key.strip()
                if key == "model name" and not model:
                    model = value.strip()
                elif key == "flags" and not flags:
                    flags = set(value.split())
                if model and flags:
                    break
    except OSError:
        pass
    return model, flags


_info: CpuInfo | None = None


def cpu_info() -> CpuInfo:
    """The CPU, read once per process (/proc/cpuinfo where there is one, and torch's capability)."""
    global _info
    if _info is None:
        import torch

        model, flags = _read_cpuinfo()
        _info = CpuInfo(model=model or platform.processor() or platform.machine(),
                        flags=frozenset(f for f in FLAGS if f in flags),
                        torch_capability=str(torch.backends.cpu.get_cpu_capability()),
                        cores=os.cpu_count() or 1)
    return _info


def default_paths(info: CpuInfo) -> dict[str, str]:
    """The rules of the module docstring."""
    return {
        "train": "bf16" if info.has("avx512_bf16", "amx_bf16") else "fp32",
        "projection": "gather",
        "logits": "int_mm" if info.has("avx512_vnni", "amx_int8") else "gather",
    }


def parse_paths(text: str) -> dict[str, str]:
    """``"op=path,op=path"`` -> {op: path}, checked against :data:`PATHS` (one-line errors)."""
    out: dict[str, str] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        op, sep, path = (s.strip() for s in item.partition("="))
        if not sep or op not in PATHS:
            raise ValueError(f"{ENV}: expected op=path with op one of {', '.join(PATHS)}, got {item!r}")
        if path not in PATHS[op]:
            raise ValueError(f"{ENV}: {op} has the paths {', '.join(PATHS[op])}, got {path!r}")
        out[op] = path
    return out


def paths() -> dict[str, str]:
    """The path of every operation: the CPU's defaults, then ``VPRLOC_KERNELS``, then :func:`forced`.
    Chosen once per process and logged once."""
    global _chosen
    if _chosen is None:
        with _lock:
            if _chosen is None:
                info = cpu_info()
                chosen = {**default_paths(info), **parse_paths(os.environ.get(ENV, ""))}
                flags = ", ".join(info.to_dict()["flags"]) or "none of " + ", ".join(FLAGS)
                _log.info("DrosoNet kernels on %s (%s; torch %s): %s", info.model, flags, info.torch_capability,
                          ", ".join(f"{op} {path}" for op, path in chosen.items()))
                _chosen = chosen
    return {**_chosen, **_forced}


def path(op: str) -> str:
    return paths()[op]


@contextlib.contextmanager
def forced(**ops: str) -> Iterator[None]:
    """Run a block with some operations on given paths (every path runs on every x86-64 CPU; the
    fast ones only where the CPU has the instructions). Process-wide: not for concurrent callers."""
    for op, p in ops.items():
        if op not in PATHS or p not in PATHS[op]:
            raise ValueError(f"unknown kernel path {op}={p!r}")
    previous = dict(_forced)
    _forced.update(ops)
    try:
        yield
    finally:
        _forced.clear()
        _forced.update(previous)


def describe() -> dict:
    """The CPU and the chosen paths, for health/info output and benchmark records."""
    return {"cpu": cpu_info().to_dict(), "kernels": paths()}
