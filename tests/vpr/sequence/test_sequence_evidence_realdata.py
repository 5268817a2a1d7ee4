"""Frames without evidence on the Nordland tuning block (../shared/data, skipped when absent): the black
summer frames at the start, the winter train standing still over them, both trains standing still at
221..229, and SIC(SAD) with and without the evidence on those frames.

The expected frame lists were read off the images by hand-written pixel arithmetic below (the mean
absolute difference of consecutive full 64x32 frames, and each frame's standard deviation), not by
the thumbnails under test."""
from __future__ import annotations

import numpy as np
import pytest

from service.vpr.sequence import SIC, AMuSIC, from_matrices, replay
from service.vpr.sequence import evidence as ev

pytestmark = pytest.mark.realdata


@pytest.fixture(scope="module")
def tuning_start():
    from service.vpr.datasets import load_traversal
    from tests.support import shared_data

    root = shared_data("nordland")
    _, summer = load_traversal(root / "summer")
    _, winter = load_traversal(root / "winter")
    return summer[:300], winter[:300]


def gray(im):
    return im.astype(np.float64).mean(axis=2) if im.ndim == 3 else im.astype(np.float64)


def test_the_data_is_what_the_judgement_says(tuning_start):
    summer, winter = tuning_start
    # full-frame arithmetic: summer 0..16 are black (std 3.0, every other early frame > 40); winter 1..16
    # repeat winter 0 (a mean absolute difference of 0 gray levels), winter 17 moves on
    std = np.array([gray(im).std() for im in summer[:40]])
    assert (std[:17] < 4).all() and (std[17:] > 40).all()
    diff = np.array([np.abs(gray(winter[i]) - gray(winter[i - 1])).mean() for i in range(1, 30)])
    assert (diff[:16] < 0.5).all() and diff[16] > 5
    # the judgement at its thresholds
    np.testing.assert_array_equal(ev.void_places(summer[:40]), np.arange(40) < 17)
    np.testing.assert_array_equal(ev.frame_evidence(winter[:30]), [True] + [False] * 16 + [True] * 13)


def test_both_trains_standing_still_at_221(tuning_start):
    summer, winter = tuning_start
    w = [np.abs(gray(winter[i]) - gray(winter[i - 1])).mean() for i in range(215, 236)]
    s = [np.abs(gray(summer[i]) - gray(summer[i - 1])).mean() for i in range(215, 236)]
    # full frames: winter 221..229 and summer 222..228 change by < 2 gray levels, their neighbours by > 7
    assert max(w[6:15]) < 2 and min(w[:5] + w[16:]) > 7, np.round(w, 1)
    assert max(s[7:14]) < 2 and min(s[:6] + s[15:]) > 7, np.round(s, 1)
    # the thumbnails at 2 gray levels find exactly those frames; at the default (1) a subset of them
    e = ev.frame_evidence(winter[210:240], still_gray=2.0)
    np.testing.assert_array_equal(np.flatnonzero(~e) + 210, np.arange(221, 230))
    # (summer 221 changes by 2.0 gray levels on the full frame: at the border)
    repeats = set(np.flatnonzero(ev.map_repeats(summer[210:240], 2.0)) + 210)
    assert set(range(222, 229)) <= repeats <= set(range(221, 229))
    assert set(np.flatnonzero(~ev.frame_evidence(winter[210:240])) + 210) <= set(range(221, 230))


@pytest.fixture(scope="module")
def sad_block(tuning_start):
    """SAD's similarities of winter 0..299 against summer 0..299."""
    from service.vpr.techniques import make_technique

    summer, winter = tuning_start
    tech = make_technique("sad").fit(summer)
    return np.asarray(tech.score_batch(winter), np.float32)


def test_sic_with_evidence_on_real_frames(tuning_start, sad_block):
    """SIC(SAD) over winter 0..299 with the frames judged: the match is SIC's own (hold off), the flag is
    held on the frames without evidence (never set there unless it was set before) and stays set
    through both trains' stop at 221..229; a held place (hold on) moves along the map's repeats there."""
    summer, winter = tuning_start
    sims = sad_block
    e, void, rep = ev.frame_evidence(winter, 2.0), ev.void_places(summer), ev.map_repeats(summer, 2.0)
    plain = replay(SIC("sad", 300), from_matrices({"sad": sims}), 300)
    judged = replay(SIC("sad", 300, void=void, repeats=rep), from_matrices({"sad": sims}), 300, evidence=e)
    np.testing.assert_array_equal(judged.matches, plain.matches)
    off = ~e | void[judged.matches]
    prev_flag = np.concatenate([[False], judged.reliable[:-1]])
    assert not (judged.reliable & off & ~prev_flag).any()
    assert judged.reliable[215:235].all()  # reliable before, through and after both trains' stop
    held = replay(SIC("sad", 300, void=void, repeats=rep, hold=True), from_matrices({"sad": sims}), 300, evidence=e)
    np.testing.assert_array_equal(np.diff(held.matches[221:229]), np.ones(7))  # along summer's 222..228
    assert (np.abs(held.matches[221:230] - np.arange(221, 230)) <= 1).all()  # within the tolerance


def test_a_music_first_selection_waits_for_frames_with_evidence(tuning_start, sad_block):
    """On winter 0..16 (still, over the black map) the first selection does not count frames 1..16: it
    ends on frame 25 (frame 0 and 17..25 are its 10 frames with evidence), not on frame 9."""
    summer, winter = tuning_start
    sims = sad_block
    mats = {"sad": sims, "sad_copy": sims[:, ::-1].copy()}
    e = ev.frame_evidence(winter)
    plain = replay(AMuSIC(list(mats), 300, select_frames=10), from_matrices(mats), 300)
    judged = replay(AMuSIC(list(mats), 300, select_frames=10), from_matrices(mats), 300, evidence=e)
    assert [r.reselected for r in plain.results[:11]] == [True] * 10 + [False]
    assert [r.reselected for r in judged.results[:27]] == [True] * 26 + [False]
