"""Sessions keeping candidate sets (``session_candidates``): served over real gRPC, the answers are the
sequence layer's own on the techniques' candidates, in threads and in worker processes alike."""
from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from service.client import LocalizationClient
from service.config import Settings
from service.serving.frames import FrameInput, decode_frame
from service.store import ModelsStore
from service.vpr.candidates import Candidates
from service.vpr.sequence import MuSIC
from tests.support.server import RunningServer, build_map, encode_all

TECHS = ("region_drosonet", "sad")
PLACES = 30
KEEP = 8
MAX_BYTES, MAX_PIXELS = 200_000, 2_000_000


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("data")
    _, queries = build_map(data_dir, "route", places=PLACES, techniques=TECHS)
    return data_dir, encode_all(queries, ".jpg")


def serve(data_dir, **extra):
    return RunningServer(Settings(data_dir=data_dir, max_frame_bytes=MAX_BYTES, max_frame_pixels=MAX_PIXELS,
                                  **extra))


def stream(srv, robot, frames, method):
    key = srv.create_key("robot")
    with LocalizationClient(srv.grpc_target, key) as client:
        with client.session(robot, "route", techniques=list(TECHS), method=method, reset=True) as session:
            answers = [session.localize(f) for f in frames]
        methods = [s.method for s in srv.ctx.sessions._sessions.values() if s.robot == robot]
    return answers, methods[0]


def library(data_dir, frames, keep):
    """MuSIC from the sequence layer on the stored techniques' candidates of the same decoded frames."""
    store = ModelsStore(data_dir)
    techs = {n: store.load_artifact("route", 1, n) for n in TECHS}
    method = MuSIC(TECHS, PLACES, candidates=keep)
    out = []
    for i, f in enumerate(frames):
        vectors = {}
        for n, t in techs.items():
            image = decode_frame(FrameInput(i, encoded=f), MAX_BYTES, MAX_PIXELS, t.input_spec())
            vectors[n] = Candidates.from_vector(t.score(image), keep)
        out.append(method.step(vectors))
    return out


def test_a_session_keeping_candidates_answers_as_the_sequence_layer_on_them(trained):
    data_dir, frames = trained
    with serve(data_dir, session_candidates=KEEP) as srv:
        answers, method = stream(srv, "robot-kept", frames, "music")
    assert method.candidates == KEEP and "sic_kids" in method.state_dict()
    expected = library(data_dir, frames, KEEP)
    assert [a["place_index"] for a in answers] == [r.match for r in expected]
    assert [a["technique"] for a in answers] == [r.technique for r in expected]
    assert [a["confidence"] for a in answers] == pytest.approx([r.confidence for r in expected], rel=1e-9)
    assert all(a["failed"] == [] for a in answers)


def test_worker_processes_hand_over_candidates_and_answer_as_the_threads(trained):
    data_dir, frames = trained
    with serve(data_dir, session_candidates=KEEP) as srv:
        threaded, _ = stream(srv, "robot-t", frames, "a_music")
    with serve(data_dir, session_candidates=KEEP, process_techniques=("region_drosonet",), technique_processes=1) as srv:
        assert srv.ctx.pools.remote("region_drosonet")
        remote, method = stream(srv, "robot-p", frames, "a_music")
        runs = srv.ctx.pools.stats()["region_drosonet"]["runs"]
    assert method.candidates == KEEP and runs > 0

    def strip(answers):
        return [{k: v for k, v in a.items() if k != "latency_ms"} for a in answers]

    assert strip(remote) == strip(threaded)


def test_by_default_a_small_map_keeps_whole_vectors_and_zero_forces_them(trained):
    data_dir, frames = trained
    with serve(data_dir) as srv:
        _, default = stream(srv, "robot-d", frames[:3], "music")
    with serve(data_dir, session_candidates=0) as srv:
        _, whole = stream(srv, "robot-w", frames[:3], "music")
    assert default.candidates == 0 and "sic_raw" in default.state_dict()
    assert whole.candidates == 0 and whole.params["candidates"] == 0


@pytest.mark.parametrize("value", [-1, 100_001])
def test_an_out_of_range_setting_is_refused(tmp_path, value):
    with pytest.raises(ValidationError, match="session_candidates"):
        Settings(data_dir=tmp_path, session_candidates=value)


def test_a_worker_process_returns_the_candidates_not_the_vector(trained):
    import asyncio

    from service.serving.pools import ProcessTechniquePool

    data_dir, frames = trained
    local = ModelsStore(data_dir).load_artifact("route", 1, "region_drosonet")

    async def scenario():
        pool = ProcessTechniquePool("region_drosonet", 1, 8, str(data_dir), MAX_BYTES, MAX_PIXELS)
        try:
            await pool.start()
            return [await pool.run_frame("route", 1, FrameInput(i, encoded=f), KEEP) for i, f in enumerate(frames[:4])]
        finally:
            pool.shutdown()

    for i, (f, got) in enumerate(zip(frames, asyncio.run(scenario()))):
        image = decode_frame(FrameInput(i, encoded=f), MAX_BYTES, MAX_PIXELS, local.input_spec())
        want = Candidates.from_vector(local.score(image), KEEP)
        assert isinstance(got, Candidates) and got.size == KEEP
        assert np.array_equal(got.ids, want.ids) and np.array_equal(got.values, want.values)
        assert (got.mean, got.std, got.floor) == (want.mean, want.std, want.floor)


def test_the_serve_flag_and_the_environment_set_it(tmp_path, monkeypatch):
    from service.config import load_settings
    from tests.security.support import run_cli

    monkeypatch.setenv("VPRLOC_SESSION_CANDIDATES", "500")
    assert load_settings(data_dir=tmp_path).session_candidates == 500
    assert load_settings(data_dir=tmp_path, session_candidates=0).session_candidates == 0
    refused = run_cli("serve", "--data-dir", tmp_path / "e", "--session-candidates", "-2", timeout=120)
    assert refused.returncode == 2 and "--session-candidates" in refused.stderr, refused.stderr
