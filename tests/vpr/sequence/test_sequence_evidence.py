"""Frames that carry no evidence (service/vpr/sequence/evidence.py): blank frames, a robot standing still.

Expected values are worked out by hand or by a loop written here from the documented rule, never by
the code under test. The real-data tests are in test_sequence_evidence_realdata.py."""
from __future__ import annotations

import numpy as np
import pytest

from service.vpr.sequence import SIC, AMuSIC, MuSIC, from_matrices, replay
from service.vpr.sequence import evidence as ev
from tests.vpr.sequence.helpers import noisy_diagonal


def test_thumbnail_blank_and_change_by_hand():
    # 32 x 64 image of 2 x 2-pixel blocks alternating 0 and 200: the 16 x 32 thumbnail alternates too
    rows, cols = np.indices((32, 64))
    board = np.where(((rows // 2) + (cols // 2)) % 2 == 0, 0, 200).astype(np.uint8)
    t = ev.thumbnail(board)
    assert t.shape == (16, 32)
    assert t[0, 0] == 0 and t[0, 1] == 200 and t[1, 0] == 200
    assert not ev.is_blank(t)  # std 100
    assert ev.change(t, ev.thumbnail(200 - board)) == 200.0
    # colour is averaged: an RGB image of (30, 60, 90) everywhere is a constant 60, blank
    rgb = np.empty((32, 64, 3), np.uint8)
    rgb[...] = (30, 60, 90)
    assert np.all(ev.thumbnail(rgb) == 60.0) and ev.is_blank(ev.thumbnail(rgb))
    # a black frame with a few gray levels of noise (Nordland's black summer frames: std 3) is blank
    rng = np.random.default_rng(0)
    assert ev.is_blank(ev.thumbnail(rng.integers(0, 7, (32, 64)).astype(np.uint8)))


def test_frame_evidence_sequence_by_hand():
    rng = np.random.default_rng(1)
    a = rng.integers(0, 256, (64, 128)).astype(np.float32)
    b = rng.integers(0, 256, (64, 128)).astype(np.float32)
    frames = [a, a + 0.5, b, b, np.zeros((64, 128)), a]
    # a is new; a + 0.5 changes every pixel by 0.5 < STILL_GRAY = 1 gray level (still); b is new; b again
    # is still;
    # black is blank; a after black changed by far more than 2
    np.testing.assert_array_equal(ev.frame_evidence(frames), [True, False, True, False, False, True])
    judge = ev.FrameEvidence()
    judge.observe(a)
    saved = judge.state()
    judge.reset()
    assert judge.observe(a + 0.5)  # after a reset the first frame has evidence
    judge.load(saved)
    assert not judge.observe(a + 0.5)  # restored: the previous frame is a again


@pytest.mark.parametrize("bad", [np.zeros((8, 8)), np.zeros((4, 4, 4, 4))])
def test_too_small_or_odd_images_are_refused(bad):
    with pytest.raises(ValueError, match="image"):
        ev.thumbnail(bad)


def test_void_places_and_their_checks():
    frames = [np.full((32, 64), 3, np.uint8), np.indices((32, 64))[1].astype(np.uint8) * 4]
    np.testing.assert_array_equal(ev.void_places(frames), [True, False])
    np.testing.assert_array_equal(ev.check_places([0, 2], 4), [True, False, True, False])
    assert ev.check_places(np.zeros(4, bool), 4) is None
    for bad, msg in (([5], "0..3"), (np.zeros(3, bool), "shape"), (["x"], "bool mask")):
        with pytest.raises(ValueError, match=msg):
            ev.check_places(bad, 4)
    with pytest.raises(ValueError, match="evidence has shape"):
        replay(SIC("a", 4), lambda t, q: np.arange(4.0), 3, evidence=[True])


def expected_flags(matches, evidence, tol: int, frames: int, n: int) -> list[bool]:
    """The documented agree rule, one frame at a time: a frame with evidence agrees when its match is
    within tol of min(prev + 1, n - 1); one without keeps the run when prev - tol <= match <=
    min(prev + 1, n - 1) + tol and restarts it otherwise; reliable = run >= frames."""
    out, run, prev = [], 0, -1
    for m, e in zip(matches, evidence):
        if e:
            run = run + 1 if prev >= 0 and abs(m - min(prev + 1, n - 1)) <= tol else 0
        elif not (prev >= 0 and prev - tol <= m <= min(prev + 1, n - 1) + tol):
            run = 0
        prev = m
        out.append(run >= frames)
    return out


def stopped_route(n: int = 300, moving: int = 60, stop: int = 30, seed: int = 2):
    """A robot that drives 60 places, stands still for 30 frames (its frames repeat, with a little
    sensor noise), then drives on: (similarity matrix, true place per frame, evidence per frame)."""
    path = np.concatenate([np.arange(moving), np.full(stop, moving - 1), np.arange(moving, moving + 60)])
    sims = noisy_diagonal(len(path), n, 0.3, seed=seed, path=path)
    rng = np.random.default_rng(seed + 1)
    sims[moving:moving + stop] = sims[moving - 1] + 0.02 * rng.standard_normal((stop, n)).astype(np.float32)
    evidence = np.ones(len(path), bool)
    evidence[moving:moving + stop] = False
    return sims, path, evidence


@pytest.mark.parametrize("make", [lambda n: SIC("a", n, f=20), lambda n: MuSIC(["a"], n, f=20),
                                  lambda n: AMuSIC(["a"], n, f=20)])
def test_flag_follows_the_rule_with_and_without_evidence(make):
    sims, path, evidence = stopped_route()
    n = sims.shape[1]
    r = replay(make(n), from_matrices({"a": sims}), len(path), evidence=evidence)
    tol, frames = make(n).reliable_tol if hasattr(make(n), "reliable_tol") else 2, 12
    np.testing.assert_array_equal(r.reliable, expected_flags(r.matches, evidence, tol, frames, n))
    plain = replay(make(n), from_matrices({"a": sims}), len(path))
    np.testing.assert_array_equal(plain.reliable, expected_flags(plain.matches, np.ones(len(path), bool), tol,
                                                                 frames, n))


def test_a_stopped_robot_stays_reliable_on_its_place():
    """The robot is reliable when it stops (60 agreeing frames). With ``hold`` the still frames
    (60..89) keep its place and its flag, and after the stop it matches the route again at once (the
    history was not filled with repeats). Matched as any frame (the default), SIC's sequential
    assumption walks the match away from a robot that stands still on a map that does not."""
    sims, path, evidence = stopped_route()
    n = sims.shape[1]
    r = replay(SIC("a", n, f=20, predict=False, hold=True), from_matrices({"a": sims}), len(path), evidence=evidence)
    assert r.reliable[59]
    assert r.reliable[60:90].all() and set(r.matches[60:90]) == {r.matches[59]}
    assert np.abs(r.matches[90:] - path[90:]).max() <= 1
    walked = replay(SIC("a", n, f=20, predict=False), from_matrices({"a": sims}), len(path), evidence=evidence)
    assert np.abs(walked.matches[60:90] - path[60:90]).max() > 5
    # without the evidence flags the still frames grow the run: a stop of 30 frames counts as 30
    # agreeing frames, so a robot that just started and stopped at once would be flagged reliable
    short = replay(SIC("a", n, f=20, predict=False), from_matrices({"a": sims[55:]}), len(path) - 55)
    held = replay(SIC("a", n, f=20, predict=False, hold=True), from_matrices({"a": sims[55:]}), len(path) - 55,
                  evidence=evidence[55:])
    assert short.reliable[5:35].any()       # 5 moving frames + still frames reach 12 agreeing frames
    assert not held.reliable[5:35].any()    # 5 frames with evidence are not 12


def three_techniques_after_a_stop(stop: int = 15, q: int = 120, n: int = 300):
    """Frames 0..stop-1: the robot stands still at place 0 in the dark; every technique repeats one
    vector, 'bad' with a tall spike at place 200 that MuSIC prefers. Then it drives: 'good' follows
    the route, 'bad' is noise."""
    path = np.concatenate([np.zeros(stop, int), np.arange(q - stop)])
    good = noisy_diagonal(q, n, 0.35, seed=1, path=path)
    bad = np.random.default_rng(3).standard_normal((q, n)).astype(np.float32)
    rng = np.random.default_rng(4)
    good[:stop] = rng.standard_normal(n).astype(np.float32)
    spike = rng.standard_normal(n).astype(np.float32)
    spike[199:202] = 12.0
    bad[:stop] = spike
    evidence = np.ones(q, bool)
    evidence[1:stop] = False  # frame 0 is the first: nothing to compare it with
    return {"good": good, "bad": bad}, path, evidence


def test_frames_without_evidence_do_not_drive_the_selection():
    """Selection of 10 frames, E = 0.9. Counted on frames 0..9 (all still), 'bad' wins every frame:
    rho = {bad: 1}, 'good' is dropped for good. Counted on the frames with evidence (0, then 15..23)
    the stage lasts 24 frames and rho is the share of MuSIC's choices on those 10 frames only."""
    mats, path, evidence = three_techniques_after_a_stop()
    kw = dict(f=20, select_frames=10, e=0.9)
    plain = replay(AMuSIC(list(mats), 300, **kw), from_matrices(mats), len(path))
    assert plain.results[9].next_wanted == ("bad",)
    for hold in (False, True):
        held = replay(AMuSIC(list(mats), 300, hold=hold, **kw), from_matrices(mats), len(path), evidence=evidence)
        assert [r.reselected for r in held.results[:24]] == [True] * 24 and not held.results[24].reselected
        counted = [held.results[i].technique for i in [0, *range(15, 24)]]
        rho = {t: counted.count(t) / 10 for t in ("good", "bad")}
        assert f"rho={rho}" in " ".join(held.results[23].notes)
    # matched as any frame (hold=False) the 14 repeats of the spike fill 'bad''s history, which still
    # wins the stage; held, they are not stored, and 'good' wins once the robot drives
    assert rho["good"] >= 0.5 and "good" in held.results[23].next_wanted
    # with hold the still frames keep frame 0's place (no map repeats given); the map repeating
    # places 1..20 moves the held place along them, one per frame
    kept = replay(AMuSIC(list(mats), 300, hold=True, **kw), from_matrices(mats), len(path), evidence=evidence)
    assert set(kept.matches[1:15]) == {kept.matches[0]}
    first = int(kept.matches[0])
    repeats = np.zeros(300, bool)
    repeats[first + 1:first + 21] = True
    moved = replay(AMuSIC(list(mats), 300, hold=True, repeats=repeats, **kw), from_matrices(mats), len(path),
                   evidence=evidence)
    np.testing.assert_array_equal(moved.matches[:15], first + np.arange(15))


def test_a_match_on_a_void_place_carries_no_evidence():
    """With places 0..9 void (black map frames), frames matched there do not count in the selection:
    the stage runs past its 10 frames until 10 frames matched elsewhere."""
    path = np.arange(100)
    mats = {"a": noisy_diagonal(100, 300, 0.3, seed=5, path=path), "b": noisy_diagonal(100, 300, 0.6, seed=6)}
    a = AMuSIC(list(mats), 300, f=20, select_frames=10, void=np.arange(10))
    r = replay(a, from_matrices(mats), 100)
    first_out = next(i for i, m in enumerate(r.matches) if m >= 10)
    stage = [i for i, res in enumerate(r.results) if res.reselected]
    assert stage == list(range(first_out + 10)), (first_out, stage)
    assert "no evidence" in " ".join(r.results[0].notes)
