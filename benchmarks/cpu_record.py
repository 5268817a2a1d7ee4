"""The CPU beside every benchmark's figures: its model, the flags that decide speed (avx2, fma, avx512f,
avx512_vnni, avx512_bf16, amx), torch's vector ISA, the DrosoNet kernel path of each operation chosen
for it (service/vpr/cpu.py) and the load average. Every script under benchmarks/ writes it as the
"cpu" entry of its JSON (``with_cpu(doc)``)."""
from __future__ import annotations

import os

from service.vpr import cpu


def cpu_record() -> dict:
    described = cpu.describe()
    return {**described["cpu"], "kernels": described["kernels"],
            "load_avg": [round(v, 2) for v in os.getloadavg()]}


def with_cpu(doc: dict) -> dict:
    """``doc`` with a "cpu" entry (:func:`cpu_record`), unless it has one."""
    doc.setdefault("cpu", cpu_record())
    return doc


def cpu_line() -> str:
    """One line for a printed table: model, flags, kernels, load."""
    r = cpu_record()
    flags = ", ".join(r["flags"]) or "no AVX2"
    kernels = ", ".join(f"{k} {v}" for k, v in r["kernels"].items())
    return (f"CPU {r['model']} ({flags}; torch {r['torch_capability']}, {r['cores']} cores); kernels {kernels}; "
            f"load {r['load_avg'][0]:.1f}")
