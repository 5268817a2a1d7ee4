"""The CPU beside every benchmark's figures: its model, the flags that decide speed (avx2, fma, avx512f,
avx512_vnni, avx512_bf16, amx), torch's vector ISA, the DrosoNet kernel path of each operation chosen
for it (service/vpr/cpu.py) and the load average. Every script under benchmarks/ writes it as the
"cpu" entry of its JSON (``with_cpu(doc)``); ``process_cpu_seconds`` reads a process's CPU time."""
from __future__ import annotations

import os
from pathlib import Path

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


def process_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far, from /proc/<pid>/stat (fields 14 and 15);
    raises OSError once the process is gone."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
