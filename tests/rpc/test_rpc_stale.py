"""Frames past their deadline (``max_frame_age_ms``): a technique worker (thread or process) never
starts on one, and the stream answers it with a STALE error instead of a late match."""
from __future__ import annotations

import asyncio
import time

import httpx
import pytest

from service.client import LocalizationClient
from service.config import Settings
from service.serving.frames import FrameStale
from service.serving.pools import TechniquePool
from tests.support.server import RunningServer, build_map, encode_all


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
    settings = Settings(data_dir=data_dir, max_frame_bytes=200_000, max_frame_pixels=2_000_000,
                        technique_workers=1, max_frame_age_ms=150)
    with RunningServer(settings) as srv:
        srv.key = srv.create_key("robot")
        srv.frames = encode_all(queries, ".jpg")
        yield srv


def test_a_frame_that_waited_too_long_gets_a_stale_answer_and_is_not_stepped(stale_server):
    """HOG's one worker thread is busy for 0.6 s (other work on the server's own pool): the robot's
    frame waits past the 150 ms limit, gets a STALE error answer, and the stream goes on."""
    srv = stale_server
    with LocalizationClient(srv.grpc_target, srv.key) as client:
        with client.session("robot-stale", "route", techniques=["hog"], reset=True) as s:
            first = s.localize(srv.frames[0])
            pool = srv.ctx.pools.pool("hog")
            blocker = asyncio.run_coroutine_threadsafe(pool.run(lambda: time.sleep(0.6)), srv.loop)
            time.sleep(0.05)
            late = s.localize(srv.frames[1])
            blocker.result(10)
            after = s.localize(srv.frames[2])
        info = client.get_session("robot-stale", "route")
    assert "place_index" in first and "place_index" in after
    assert late["seq"] == 2 and late["error"] == "STALE" and "waited" in late["message"], late
    assert info.frames == 2 and info.dropped_frames == 0  # not stepped; answered, so not a dropped frame
    operator = srv.create_key("operator")
    text = httpx.get(f"{srv.http_url}/metrics", headers={"authorization": f"Bearer {operator}"}).text
    assert 'vprloc_frames_total{map="route",outcome="stale"} 1.0' in text


def test_the_same_wait_without_a_limit_is_answered_late(stale_server, tmp_path):
    srv = stale_server
    settings = srv.settings.model_copy(update={"max_frame_age_ms": 0.0})
    with RunningServer(settings) as other:
        key = other.create_key("robot")
        with LocalizationClient(other.grpc_target, key) as client:
            with client.session("robot-late", "route", techniques=["hog"], reset=True) as s:
                s.localize(srv.frames[0])
                pool = other.ctx.pools.pool("hog")
                blocker = asyncio.run_coroutine_threadsafe(pool.run(lambda: time.sleep(0.6)), other.loop)
                time.sleep(0.05)
                late = s.localize(srv.frames[1])
                blocker.result(10)
    assert "place_index" in late and late["latency_ms"] >= 400, late


@pytest.mark.parametrize("value", ["-1", "nan", "soon"])
def test_a_bad_max_frame_age_flag_is_refused(value, capsys):
    from service.cli import build_parser

    with pytest.raises(SystemExit) as exit_info:
        build_parser().parse_args(["serve", "--max-frame-age-ms", value])
    assert exit_info.value.code == 2
    assert "--max-frame-age-ms" in capsys.readouterr().err
