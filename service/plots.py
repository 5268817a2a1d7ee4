"""Figures of an evaluation: PR curves of every method (both conventions) and the technique chosen per
frame by MuSIC / A-MuSIC with the re-selections marked (the thesis's Fig. 5.6 / 5.7)."""
from __future__ import annotations

from typing import Mapping

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from .vpr.metrics import GroundTruth, pr_curve_standard, pr_curve_vprbench  # noqa: E402


def plot_pr_curves(results: Mapping, gt: GroundTruth, path: str) -> None:
    """Two panels: VPR-Bench PR curves (the thesis's convention) and standard single-match ones."""
    fig = pr_figure(results, gt)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def pr_figure(results: Mapping, gt: GroundTruth):
    """The PR figure; each panel's legend sits below its axes, never over the curves (which crowd the
    upper left and lower right corners a legend would otherwise take)."""
    rows = -(-len(results) // 2)  # legend rows at two entries a row
    fig, axes = plt.subplots(1, 2, figsize=(12, 5 + 0.22 * rows), constrained_layout=True)
    for ax, curve_fn, title, key in (
        (axes[0], pr_curve_vprbench, "VPR-Bench convention (recall among correct matches)", "auc_vprbench"),
        (axes[1], pr_curve_standard, "Standard single-match convention", "auc"),
    ):
        for name, res in results.items():
            precision, recall, _ = curve_fn(res.matches, res.confidences, gt)
            ax.plot(recall, precision, label=f"{name} (AUC {res.metrics[key]:.3f})", lw=1.5)
        ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1.02), ylim=(0, 1.02), title=title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, frameon=False)
    return fig


def plot_selection(results: Mapping, path: str) -> bool:
    """Technique chosen per frame for every method that chooses; False if there is none."""
    choosers = {n: r for n, r in results.items() if r.chosen is not None and len(set(r.chosen) - {""}) > 0}
    if not choosers:
        return False
    fig, axes = plt.subplots(len(choosers), 1, figsize=(12, 2.2 + 1.3 * len(choosers)), squeeze=False,
                             constrained_layout=True)
    for ax, (name, res) in zip(axes[:, 0], choosers.items()):
        names = sorted(set(res.chosen))
        y = [names.index(c) for c in res.chosen]
        ax.scatter(range(len(y)), y, s=6, marker="s")
        for frame in res.reselection_frames or []:
            ax.axvline(frame, color="tab:red", alpha=0.35, lw=0.8)
        ax.set_yticks(range(len(names)), names)
        ax.set(xlabel="frame", title=f"{name}: technique chosen per frame (red: re-selection)")
        ax.grid(axis="x", alpha=0.3)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True
