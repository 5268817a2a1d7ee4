"""The evaluation figures: every PR panel's legend lies outside its axes (it never covers a curve)."""
from __future__ import annotations

import numpy as np

from service.plots import plot_pr_curves, pr_figure
from service.vpr.evaluation import run_precomputed
from service.vpr.metrics import GroundTruth


def _results(n: int = 40, methods=("A", "B", "sic(A)", "sic(B)", "mpf(A,B)")):
    rng = np.random.default_rng(0)
    matrices = {name: rng.random((n, n)) + np.eye(n) * scale for name, scale in (("A", 1.0), ("B", 0.4))}
    gt = GroundTruth.from_tolerance(n, n, 1)
    return run_precomputed(list(methods), matrices, gt), gt


def test_pr_legends_sit_below_the_axes(tmp_path):
    results, gt = _results()
    fig = pr_figure(results, gt)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    for ax in fig.axes:
        legend = ax.get_legend()
        assert legend is not None and len(legend.get_texts()) == len(results)
        box, frame = legend.get_window_extent(renderer), ax.get_window_extent(renderer)
        assert box.y1 <= frame.y0, (box, frame)  # wholly below the plotting area
        assert box.x0 >= 0 and box.x1 <= fig.bbox.x1 and box.y0 >= 0  # and inside the figure
    path = tmp_path / "pr.png"
    plot_pr_curves(results, gt, str(path))
    assert path.read_bytes().startswith(b"\x89PNG")
