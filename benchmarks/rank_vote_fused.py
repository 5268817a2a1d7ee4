"""RegionDrosoNet's default vote (reciprocal rank fusion) fused per net against the NumPy rank vote of
the exact integer logits (``service.vpr.votes.rank_vote``, the unfused path), in one process, call by
call in turn (ABBA), on the model and frames of benchmarks/kernel_targets.py (Nordland 0..999).

    python benchmarks/rank_vote_fused.py

Checks that both give the same votes, then reports CPU-time medians of one thread: the single-frame
match and the batch of 16 per query, and the median of the per-pair ratios. Writes
benchmarks/results/rank_vote_fused.json.
"""
import json
import os
import sys
import time
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parent))
import numba  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

import kernel_targets as kt  # noqa: E402
from cpu_record import cpu_line, cpu_record  # noqa: E402
from service.vpr import votes  # noqa: E402
from service.vpr.artifacts import load_technique  # noqa: E402

kt.ensure_model()
tech = load_technique(kt.MODEL)
ens = tech.ensemble
q = kt.frames(64)
enc = tech.encode_batch(q)
torch.set_num_threads(1)
numba.set_num_threads(1)


def old_single(x):
    logits = ens.logits(x)
    a = np.rint(logits / ens.scale[:, None]).astype(np.int16)
    return votes.rank_vote(a, tech.vote, tech.top_k, tech.vote_offset).astype(np.float32)

def old_batch(b):
    return votes.rank_vote(ens.int_logits_batch(b).numpy(), tech.vote, tech.top_k, tech.vote_offset).astype(np.float32)

assert all(np.array_equal(old_single(enc[i]), tech.match(enc[i])) for i in range(16))
assert np.array_equal(old_batch(enc[:16]), tech._match_block(enc[:16]))
l0 = os.getloadavg()[0]
res = {}
calls = {"single": (lambda i: old_single(enc[i % 64]), lambda i: tech.match(enc[i % 64]), 1, 300),
         "batch16": (lambda i: old_batch(enc[16 * (i % 4):16 * (i % 4) + 16]),
                     lambda i: tech._match_block(enc[16 * (i % 4):16 * (i % 4) + 16]), 16, 30)}
for name, (fo, fn, size, n) in calls.items():
    t = {"old": [], "new": []}
    for i in range(n):
        for lab, f in ((("old", fo), ("new", fn)) if i % 2 == 0 else (("new", fn), ("old", fo))):
            c0 = time.thread_time()
            f(i)
            t[lab].append((time.thread_time() - c0) * 1e3 / size)
    r = np.array(t["old"]) / np.array(t["new"])
    res[name] = {"old_cpu_ms": float(np.median(t["old"])), "new_cpu_ms": float(np.median(t["new"])),
                 "gain_median_of_pairs": float(np.median(r)), "pairs": n}
    print(f"{name:8s} CPU ms per query: NumPy rank vote {res[name]['old_cpu_ms']:.3f}, fused "
          f"{res[name]['new_cpu_ms']:.3f}, x{res[name]['gain_median_of_pairs']:.2f} (median of {n} pairs)", flush=True)
doc = {"cpu": cpu_record(), "vote": tech.vote, "top_k": tech.top_k, "offset": tech.vote_offset,
       "load_avg_1m": [l0, os.getloadavg()[0]], **res, "command": "python benchmarks/rank_vote_fused.py"}
(Path(__file__).resolve().parent / "results" / "rank_vote_fused.json").write_text(json.dumps(doc, indent=1))
print(cpu_line())
