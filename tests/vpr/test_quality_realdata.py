"""Quality on real data the defaults were not chosen on: Nordland places 1000..1499 (a slice of the
validation block; winter queries against the summer map, tolerance 1), RegionDrosoNet, HOG and SAD
with their defaults, every sequence method as a user builds it (``spec.build``).

Each threshold is the value measured on this slice (seed 0; in brackets) less a margin; the full
validation-block figures are ``benchmarks/quality_protocol.py``'s. Skipped without ../shared/data.
"""
from __future__ import annotations

import pytest

from service.vpr.metrics import evaluate_similarity
from service.vpr.sequence import build, from_matrices, replay
from tests.support.nordland import SLICE, validation_slice

pytestmark = pytest.mark.realdata
TECHS = "region_drosonet,hog,sad"


@pytest.fixture(scope="module")
def scored():
    return validation_slice()


def _run(method: str, scored):
    n = SLICE[1]
    r = replay(build(method, n), from_matrices(scored.similarity), n)
    m = r.evaluate(scored.gt)
    ok = scored.gt.correct_mask(r.matches[:, None])[:, 0]
    m["precision_flagged"] = float(ok[r.reliable].mean()) if r.reliable.any() else None
    m["coverage"] = float(r.reliable.mean())
    m["runs"] = r.technique_runs
    return m


def test_region_drosonet_against_hog(scored):
    """RegionDrosoNet is still behind HOG in R@1 at 64x32 input (0.376 against 0.564 on this slice).
    Its time per query against HOG's (0.24-0.39, interleaved) is a speed figure: measured by
    ``benchmarks/quality_protocol.py --timing``, not asserted here (a busy machine moves it)."""
    rdn = evaluate_similarity(scored.similarity["region_drosonet"], scored.gt)
    hog = evaluate_similarity(scored.similarity["hog"], scored.gt)
    assert rdn["recall_at_1"] >= 0.55 * hog["recall_at_1"], (rdn, hog)


def test_sic_of_region_drosonet_at_least_sic_of_hog(scored):
    """With the sequence layer RegionDrosoNet overtakes HOG (SIC R@1 1.000 against 0.980) and ties it in
    PR-AUC (0.998 both: trained on the fp32 path, RegionDrosoNet's is >= HOG's; on the bf16 path, taken
    where the CPU has avx512_bf16, 0.997996 against 0.998 on an AMD EPYC Zen 5), so the AUC margin is 0.001."""
    rdn, hog = _run("sic(region_drosonet)", scored), _run("sic(hog)", scored)
    assert rdn["recall_at_1"] >= hog["recall_at_1"] >= 0.95, (rdn, hog)
    assert rdn["auc"] >= hog["auc"] - 0.001, (rdn, hog)


def test_default_music_matches_the_best_sic_and_beats_the_thesis_preset(scored):
    """Default MuSIC 1.000 against the thesis preset's 0.974 on this slice (with the defaults of issue
    25: clip, predicted places, the rank vote); thresholds: measured - 0.01, the gap (0.026) - 0.016."""
    best_sic = max(_run(f"sic({t})", scored)["recall_at_1"] for t in TECHS.split(","))
    default, thesis = _run(f"music({TECHS})", scored), _run(f"music({TECHS};preset=thesis)", scored)
    assert default["recall_at_1"] >= best_sic - 0.01
    assert default["recall_at_1"] >= 0.99, default
    assert default["recall_at_1"] >= thesis["recall_at_1"] + 0.01, (default, thesis)


def test_default_a_music_keeps_music_quality_with_fewer_runs(scored):
    """Default A-MuSIC: MuSIC's R@1 (0.996 both) at 41% of its runs (620 of 1500). Table 5.2's
    parameters (W = 3, the theta error) let the match wander: 0.452."""
    music = _run(f"music({TECHS})", scored)
    a = _run(f"a_music({TECHS})", scored)
    assert a["recall_at_1"] >= music["recall_at_1"] - 0.02, (a, music)
    assert a["runs"] <= 0.50 * music["runs"], (a["runs"], music["runs"])
    thesis = _run(f"a_music({TECHS};preset=thesis)", scored)
    assert thesis["recall_at_1"] <= a["recall_at_1"] - 0.3


def test_reliable_flag_precision(scored):
    """The default flag (``base.AGREE_FRAMES`` = 12 agreeing frames, +-2; chosen on the tuning block for
    a precision >= 0.99) here, measured: precision among flagged matches 1.000 for MuSIC, SIC(HOG) and
    SIC(SAD), coverage 0.976 / 0.974 / 0.966. Thresholds: precision 0.99 (measured - 0.01), coverage
    measured - 0.05; the flagged matches are at least as often right as all matches."""
    for method, floor, cover in ((f"music({TECHS})", 0.99, 0.92), ("sic(hog)", 0.99, 0.92), ("sic(sad)", 0.99, 0.91)):
        m = _run(method, scored)
        assert m["precision_flagged"] is not None and m["precision_flagged"] >= floor, (method, m)
        assert m["coverage"] >= cover, (method, m)
        assert m["precision_flagged"] >= m["recall_at_1"], (method, m)


def test_the_slice_is_the_validation_block():
    start, count = SLICE
    assert start >= 1000 and start + count <= 2000 and count >= 500
