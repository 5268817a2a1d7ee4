"""The two training paths of service/vpr/cpu.py (fp32, and bf16 where the CPU has it natively) give the
same accuracy on real data: a 150-place slice of the Nordland tuning block (places 300..449, winter
against summer, tolerance 1). bf16 is emulated on CPUs without it (~6x slower here), so the ensemble
is RegionDrosoNet on two of its grids, (1,1) and (2,4): 18 nets, the default schedule and vote."""
from __future__ import annotations

import pytest

from service.vpr import cpu
from service.vpr.datasets import load_traversal
from service.vpr.metrics import GroundTruth, evaluate_similarity
from service.vpr.techniques import make_technique

pytestmark = pytest.mark.realdata
BLOCK = slice(300, 450)
MARGIN = 0.02  # measured: R@1 0.613 on both paths, VPR-Bench AUC 0.942 (fp32) against 0.943 (bf16)


def test_fp32_and_bf16_training_reach_the_same_accuracy():
    from tests.support import shared_data

    root = shared_data("nordland")
    refs = load_traversal(root / "summer")[1][BLOCK]
    queries = load_traversal(root / "winter")[1][BLOCK]
    gt = GroundTruth.from_tolerance(len(queries), len(refs), 1)
    metrics, weights = {}, {}
    for path in cpu.PATHS["train"]:
        with cpu.forced(train=path):
            tech = make_technique("region_drosonet", seed=0, grids=[[1, 1], [2, 4]]).fit(refs)
        weights[path] = tech.ensemble.wq
        metrics[path] = evaluate_similarity(tech.score_batch(queries), gt)
    assert (weights["fp32"] != weights["bf16"]).any()  # two different trainings, not one path twice
    for key in ("recall_at_1", "auc_vprbench", "auc"):
        assert abs(metrics["fp32"][key] - metrics["bf16"][key]) <= MARGIN, (key, metrics)
    assert metrics["fp32"]["recall_at_1"] > 0.4, metrics  # chance is 3 / 150
