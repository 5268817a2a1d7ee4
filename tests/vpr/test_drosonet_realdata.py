"""The DrosoNet family on real data (a 200-place Nordland block, winter against summer, tolerance 1):
RegionDrosoNet beats Voting, which beats a single DrosoNet, in R@1 and both AUCs. RegionDrosoNet
against HOG is tests/vpr/test_quality_realdata.py; the full comparison is
benchmarks/quality_protocol.py."""
from __future__ import annotations

import numpy as np
import pytest

from service.vpr.datasets import load_traversal
from service.vpr.metrics import GroundTruth, evaluate_similarity
from service.vpr.techniques import make_technique

pytestmark = pytest.mark.realdata
BLOCK = slice(1000, 1200)


@pytest.fixture(scope="module")
def nordland_block(request):
    from tests.support import shared_data

    root = shared_data("nordland")
    _, refs = load_traversal(root / "summer")
    _, queries = load_traversal(root / "winter")
    return refs[BLOCK], queries[BLOCK]


def test_region_drosonet_beats_voting_beats_drosonet(nordland_block):
    refs, queries = nordland_block
    gt = GroundTruth.from_tolerance(len(queries), len(refs), 1)
    scores = {}
    for name in ("region_drosonet", "voting", "drosonet"):
        tech = make_technique(name, seed=0).fit(refs)
        scores[name] = evaluate_similarity(tech.score_batch(queries), gt)
    for key in ("recall_at_1", "auc_vprbench", "auc"):
        r, v, d = (scores[n][key] for n in ("region_drosonet", "voting", "drosonet"))
        assert r > v > d, (key, scores)


def test_int8_model_keeps_the_float_ranking_on_real_data(nordland_block):
    """Thesis ch. 3.1.1 (8-bit weights): what counts is an int8 model whose scores match the float model's ranking."""
    refs, queries = nordland_block
    q8 = make_technique("region_drosonet", seed=0).fit(refs)
    fl = make_technique("region_drosonet", seed=0, quantize=False).fit(refs)
    s8, sf = q8.score_batch(queries), fl.score_batch(queries)
    agree = np.mean(s8.argmax(axis=1) == sf.argmax(axis=1))
    assert agree >= 0.95, agree
