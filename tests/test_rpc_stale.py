"""Frames past their deadline (``max_frame_age_ms``): a technique worker never starts on one; a stream
drops it only when a newer frame of the robot waits, and reports it like a frame the newest one
replaced; a frame with nothing newer behind it is always answered."""
from __future__ import annotations

import asyncio
import threading
import time

import httpx
import pytest

from service.client import LocalizationClient, encode_frame
from service.config import Settings
from service.rpc.gen.vprloc.v1 import localization_pb2 as pb
from service.workers import FrameStale, TechniquePool
from tests.serving import RunningServer, build_map, encode_all


def test_a_thread_pool_does_not_start_a_frame_past_its_deadline():
    ran = []

    def work(tag, seconds=0.0):
        def fn():
            ran.append(tag)
            time.sleep(seconds)
            return tag
        return fn

    async def scenario():
        pool = TechniquePool("t", workers=1, queue_limit=4)
        try:
            with pytest.raises(FrameStale, match="past its deadline"):
                await pool.run(work("late"), deadline=time.perf_counter() - 1e-3)
            assert await pool.run(work("in time"), deadline=time.perf_counter() + 10) == "in time"
            # the only worker is busy for 0.4 s: a frame queued behind it with 50 ms to go is not started
            busy = asyncio.ensure_future(pool.run(work("busy", 0.4)))
            await asyncio.sleep(0.05)
            with pytest.raises(FrameStale):
                await pool.run(work("queued"), deadline=time.perf_counter() + 0.05)
            await busy
            return pool
        finally:
            pool.shutdown()

    pool = asyncio.run(scenario())
    assert ran == ["in time", "busy"]
    assert pool.inflight == 0 and pool.runs == 2  # a stale frame is not a measured run


def test_a_bad_max_frame_age_is_refused(tmp_path):
    with pytest.raises(ValueError, match="max_frame_age_ms"):
        Settings(data_dir=tmp_path, max_frame_age_ms=-1)


@pytest.fixture(scope="module")
def stale_server(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("data")
    _, queries = build_map(data_dir, "route", places=30)
    # every frame is past its deadline by the time a technique could start on it
    settings = Settings(data_dir=data_dir, max_frame_bytes=200_000, max_frame_pixels=2_000_000,
                        max_frame_age_ms=0.001)
    with RunningServer(settings) as srv:
        srv.key = srv.create_key("robot")
        srv.frames = encode_all(queries, ".jpg")
        yield srv


def test_a_flood_of_stale_frames_keeps_only_frames_with_nothing_newer(stale_server):
    srv = stale_server
    with LocalizationClient(srv.grpc_target, srv.key) as client:
        with client.session("robot-stale", "route", techniques=["hog", "sad"], reset=True) as s:
            for i in range(60):
                s.send(srv.frames[i % len(srv.frames)])
            s._requests.put(pb.LocalizeRequest(frame=encode_frame(srv.frames[0], 61)))
            answers = []
            while not answers or answers[-1]["seq"] != 61:
                answers.append(s.receive())
        info = client.get_session("robot-stale", "route")
    dropped = sum(a["dropped_before"] for a in answers)
    assert len(answers) + dropped == 61  # every frame answered or reported as dropped
    assert dropped > 0
    assert info.dropped_frames == dropped and info.frames == len(answers)
    seqs = [a["seq"] for a in answers]
    assert seqs == sorted(seqs) and seqs[-1] == 61  # the last frame had nothing newer: answered
    operator = srv.create_key("operator")
    text = httpx.get(f"{srv.http_url}/metrics", headers={"authorization": f"Bearer {operator}"}).text
    stale = [line for line in text.splitlines() if line.startswith('vprloc_frames_total{map="route",outcome="stale"}')]
    assert stale and float(stale[0].split()[-1]) > 0, [ln for ln in text.splitlines() if "frames_total" in ln]  # dropped for their age, not only replaced


def test_a_robot_waiting_for_each_answer_always_gets_it(stale_server):
    srv = stale_server
    with LocalizationClient(srv.grpc_target, srv.key) as client:
        with client.session("robot-patient", "route", techniques=["hog"], reset=True) as s:
            answers = [s.localize(f) for f in srv.frames[:8]]
    assert [a["seq"] for a in answers] == list(range(1, 9))
    assert all("place_index" in a and a["dropped_before"] == 0 for a in answers)
