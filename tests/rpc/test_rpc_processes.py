"""Techniques scored in worker processes (``VPRLOC_PROCESS_TECHNIQUES``): the same answers as the
threaded pools, bad frames still rejected per frame, and a killed worker process costs only its frames."""
from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from service.client import LocalizationClient
from service.config import Settings
from tests.support.server import RunningServer, build_map, encode_all

TECHS = ["region_drosonet", "hog"]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("data")
    refs, queries = build_map(data_dir, "route", places=30, techniques=tuple(TECHS))
    return data_dir, refs, queries


def serve(data_dir, **extra):
    return RunningServer(Settings(data_dir=data_dir, max_frame_bytes=200_000, max_frame_pixels=2_000_000, **extra))


_KEYS: dict = {}  # one robot key per data dir: a robot's saved session belongs to the key that opened it


def stream(srv, robot, frames, techniques):
    key = _KEYS.get(srv.settings.data_dir) or _KEYS.setdefault(srv.settings.data_dir, srv.create_key("robot"))
    with LocalizationClient(srv.grpc_target, key) as client:
        with client.session(robot, "route", techniques=techniques, reset=True) as session:
            return [session.localize(f) for f in frames]


def strip(answers):
    return [{k: v for k, v in a.items() if k != "latency_ms"} for a in answers]


@pytest.mark.parametrize("remote", [("region_drosonet",), ("region_drosonet", "hog")])
def test_worker_processes_answer_as_the_threaded_pools(trained, remote):
    data_dir, _, queries = trained
    frames = encode_all(queries, ".jpg")
    with serve(data_dir) as srv:
        threaded = stream(srv, "robot-t", frames, TECHS)
    with serve(data_dir, process_techniques=remote, technique_processes=2) as srv:
        assert all(srv.ctx.pools.remote(n) for n in remote)
        answers = stream(srv, "robot-p", frames, TECHS)
        stats = srv.ctx.pools.stats()
    assert strip(answers) == strip(threaded)
    assert all(stats[n]["runs"] > 0 and stats[n]["cost_ms"] > 0 for n in remote)


def test_bad_frames_are_rejected_by_the_workers_and_the_stream_goes_on(trained):
    data_dir, _, queries = trained
    good = encode_all(queries[:3], ".jpg")
    with serve(data_dir, process_techniques=("region_drosonet",)) as srv:
        key = srv.create_key("robot")
        with LocalizationClient(srv.grpc_target, key) as client:
            with client.session("robot-bad", "route", techniques=["region_drosonet"], reset=True) as session:
                first = session.localize(good[0])
                bad = session.localize(b"\xff\xd8 not a jpeg at all")
                empty = session.localize(b"")
                after = session.localize(good[1])
            info = client.get_session("robot-bad", "route")
    assert "place_index" in first and "place_index" in after
    assert bad["error"] == "INVALID_IMAGE" and empty["error"] == "EMPTY", (bad, empty)
    assert info.frames == 2, info  # the rejected frames never reached the sequence state


def test_a_killed_worker_process_costs_only_its_frames(trained):
    data_dir, _, queries = trained
    frames = encode_all(queries, ".jpg")
    with serve(data_dir, process_techniques=("region_drosonet",), technique_processes=2) as srv:
        key = srv.create_key("robot")
        with LocalizationClient(srv.grpc_target, key) as client:
            with client.session("robot-kill", "route", techniques=["region_drosonet"], reset=True) as session:
                before = [session.localize(f) for f in frames[:5]]
                pool = srv.ctx.pools.pool("region_drosonet")
                pids = pool.pids()  # the worker processes of the pool
                os.kill(pids[0], signal.SIGKILL)
                time.sleep(0.5)
                after = [session.localize(f) for f in frames[5:15]]
        assert pool.restarts == 1
    assert all("place_index" in a for a in before)
    answered = [a for a in after if "place_index" in a]
    assert len(answered) >= 9  # at most the frame that met the broken pool failed its technique


def test_unknown_process_technique_is_a_settings_error(tmp_path):
    with pytest.raises(ValueError, match="unknown technique"):
        Settings(data_dir=tmp_path, process_techniques="region_drosonet,no_such")


def test_a_worker_process_scores_as_in_process_and_refuses_a_stale_frame(trained):
    import asyncio

    from service.serving.frames import FrameInput
    from service.store import ModelsStore
    from service.serving.frames import FrameStale
    from service.serving.pools import ProcessTechniquePool

    data_dir, _, queries = trained
    frames = encode_all(queries[:3], ".jpg")
    local = ModelsStore(data_dir).load_artifact("route", 1, "region_drosonet")

    async def scenario():
        pool = ProcessTechniquePool("region_drosonet", 1, 8, str(data_dir), 200_000, 2_000_000)
        try:
            await pool.start()
            scores = [await pool.run_frame("route", 1, FrameInput(i, encoded=f)) for i, f in enumerate(frames)]
            with pytest.raises(FrameStale, match="past its deadline"):
                await pool.run_frame("route", 1, FrameInput(9, encoded=frames[0], deadline=time.perf_counter() - 1e-3))
            return scores, pool.runs, pool.shutdown()
        finally:
            pool.shutdown()

    scores, runs, exit_codes = asyncio.run(scenario())
    assert exit_codes == [0]  # the worker left by itself when its socket closed, not killed
    import cv2

    for f, s in zip(frames, scores):
        expected = local.score(cv2.cvtColor(cv2.imdecode(np.frombuffer(f, np.uint8), cv2.IMREAD_COLOR),
                                            cv2.COLOR_BGR2GRAY))
        assert np.array_equal(s, expected)
    assert runs == 3  # the stale frame was not scored
