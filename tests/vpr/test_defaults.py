"""Every default in code is the winner its committed tuning script wrote (benchmarks/results/tuning/),
and ``preset=thesis`` keeps the thesis's exact settings. Reverting a default without re-running its
grid fails here."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.vpr import drosonet
from service.vpr.sequence import a_music, base, sic
from service.vpr.techniques import make_technique
from service.vpr.techniques.droso import RegionDrosoNet

RESULTS = Path(__file__).resolve().parents[2] / "benchmarks" / "results" / "tuning"


def winner(name: str) -> dict:
    doc = json.loads((RESULTS / f"{name}.json").read_text())
    assert doc["block"].startswith("nordland 0..999 (tuning)")  # chosen on the tuning block only
    assert doc["grid"] and doc["rule"]  # the whole grid and the rule are in the JSON
    return doc["winner"]


def test_region_drosonet_defaults_are_the_tuning_winners():
    sch, vote = winner("schedule"), winner("vote")
    assert (drosonet.DEFAULT_SCHEDULE.lr, drosonet.DEFAULT_SCHEDULE.epochs) == (sch["lr"], sch["epochs"])
    p = make_technique("region_drosonet").params()
    assert (p["lr"], p["epochs"]) == (sch["lr"], sch["epochs"])
    assert (p["vote"], p["top_k"]) == (vote["vote"], vote["top_k"])
    if "temperature" in vote:
        assert p["vote_temperature"] == vote["temperature"]
    if "offset" in vote:
        assert p["vote_offset"] == vote["offset"]


def test_sequence_defaults_are_the_tuning_winners():
    assert sic.DEFAULT_CLIP == winner("clip")["clip"]
    assert sic.DEFAULT_PREDICT == winner("predict")["predict"]
    fw = winner("fw")
    assert (sic.DEFAULT_F, sic.DEFAULT_W) == (fw["f"], fw["w"])
    assert (a_music.DEFAULT_F, a_music.DEFAULT_W) == (fw["f"], fw["w"])
    rule = winner("rule")
    assert (sic.DEFAULT_RULE, sic.DEFAULT_CONFIDENCE) == (rule["rule"], rule["confidence"])
    assert sic.DEFAULT_CANDIDATES == winner("candidates")["candidates"]
    am = winner("amusic")
    assert (a_music.DEFAULT_E, a_music.DEFAULT_P, a_music.DEFAULT_ERROR) == (am["e"], am["p"], am["error"])
    assert a_music.DEFAULT_SELECT_FRAMES == am["select_frames"]
    assert a_music.DEFAULT_SELECT_HISTORY == am["select_history"]
    rel = winner("reliable")
    assert (base.AGREE_FRAMES, base.AGREE_TOL) == (rel["reliable_frames"], rel["reliable_tol"])
    # the objects built with no options carry them
    m = sic.SIC("a", 1000)
    assert (m.F, m.W, m.rule, m.confidence, m.clip) == (fw["f"], fw["w"], rule["rule"], rule["confidence"],
                                                        winner("clip")["clip"])


def test_thesis_presets_are_the_thesis():
    """ch. 5.2.3 (SIC / MuSIC: K 200, F 20, W 1, theta rule and confidence), Table 5.2 (A-MuSIC: K 200,
    F 25, E 0.7, W 3, P 0.01), ch. 4 / 3.2.1 (RegionDrosoNet: 41 regions, Z 2, K 20, softmax, lr 1e-3 x 200)."""
    from service.vpr.sequence import build

    m = build("music(a,b;preset=thesis)", 500)
    assert (m.F, m.W, m.rule, m.confidence, m.clip) == (20, 1, "theta", "theta", "none")
    assert m.params["k"] == 200 and m.params["predict"] is False
    a = build("a_music(a,b;preset=thesis)", 500)
    p = a.params
    assert (p["k"], p["f"], p["w"], p["e"], p["p"], p["rule"], p["error"]) == (200, 25, 3, 0.7, 0.01, "theta", "theta")
    assert p["select_frames"] == 25 and p["clip"] == "none" and p["predict"] is False
    assert "select_history" not in p  # the thesis's full history
    t = RegionDrosoNet.THESIS_PARAMS
    assert (t["epochs"], t["lr"], t["top_k"], t["vote"], t["vote_temperature"], t["nets_per_region"]) == (
        200, 1e-3, 20, "softmax", 1.0, 2)
    assert drosonet.TrainSchedule.thesis() == drosonet.TrainSchedule(epochs=200, lr=1e-3, batch_size=None)


@pytest.mark.parametrize("name", ["schedule", "vote", "clip", "predict", "fw", "rule", "candidates", "amusic",
                                  "reliable"])
def test_every_choice_has_its_json(name):
    winner(name)


def test_vote_under_the_sequence_defaults_and_the_evidence_thresholds():
    """vote_sequences.json re-scored the vote grid under today's SIC / MuSIC defaults: its winner is the
    vote in code. evidence.json chose "off" (no evidence unless a caller passes it); the thresholds
    and ``hold`` are its best setting with evidence on."""
    from service.vpr.sequence import evidence

    vote = winner("vote_sequences")
    p = make_technique("region_drosonet").params()
    assert (p["vote"], p["top_k"], p["vote_offset"]) == (vote["vote"], vote["top_k"], vote["offset"])
    assert winner("evidence") == "off"
    doc = json.loads((RESULTS / "evidence.json").read_text())["winner_with_evidence"]
    assert (evidence.STILL_GRAY, evidence.BLANK_STD, sic.DEFAULT_HOLD) == (doc["still_gray"], doc["blank_std"],
                                                                           doc["hold"])
    assert sic.SIC("a", 10).hold is sic.DEFAULT_HOLD and a_music.AMuSIC(["a"], 10)._music.hold is sic.DEFAULT_HOLD
