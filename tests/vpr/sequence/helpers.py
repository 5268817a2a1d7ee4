"""Synthetic similarity data and a brute-force SIC for the sequence-layer tests (no tests here)."""
from __future__ import annotations

import numpy as np


def noisy_diagonal(n_q: int, n_ref: int, noise: float, seed: int, width: float = 1.5,
                   path: np.ndarray | None = None, dtype=np.float32) -> np.ndarray:
    """(n_q, n_ref) similarities: a Gaussian bump at the true place ``path[q]`` plus noise."""
    rng = np.random.default_rng(seed)
    if path is None:
        path = np.arange(n_q) % n_ref
    places = np.arange(n_ref)[None, :]
    bump = np.exp(-0.5 * ((places - np.asarray(path)[:, None]) / width) ** 2)
    return (bump + noise * rng.standard_normal((n_q, n_ref))).astype(dtype)


def correct_rate(matches, path, tol: int = 1) -> float:
    return float(np.mean(np.abs(np.asarray(matches) - np.asarray(path)) <= tol))


def brute_sic(history: list[np.ndarray | None], k: int, f: int, w: int, both: bool = False):
    """Eq. 5.1/5.2 straight from the definition. ``history[-1]`` is the current vector, ``None``
    marks a frame the technique did not score. Values are read as float32 (as stored) and z-scored
    with the float64 mean/std of the vector as given. Returns (match, theta_m, theta by place)."""
    cur = history[-1]
    n = cur.shape[0]
    K = min(k, n)
    cand = np.argsort(-cur, kind="stable")[:K]
    theta = {}
    for c in cand:
        tot_f = tot_b = 0.0
        for ff in range(f + 1):
            if ff >= len(history) or history[-1 - ff] is None:
                continue
            s = history[-1 - ff]
            mu, sd = float(np.mean(s.astype(np.float64))), float(np.std(s.astype(np.float64)))
            if sd == 0:
                continue
            z = (s.astype(np.float32).astype(np.float64) - mu) / sd
            for sign in ((1, -1) if both else (1,)):
                centre = c - sign * ff
                lo, hi = max(centre - w, 0), min(centre + w, n - 1)
                if lo > hi:
                    continue
                val = z[lo:hi + 1].max()
                if sign == 1:
                    tot_f += val
                else:
                    tot_b += val
        theta[int(c)] = max(tot_f, tot_b) if both else tot_f
    m = max(theta, key=lambda c: (theta[c], cur[c], -c))
    return m, theta[m], theta
