"""Dynamic batching across robots (issue 21, 2) over real gRPC servers on loopback.

Many robots stream at once to a server that scores frames of different robots together
(``max_batch`` 16, one worker thread per technique, a batch delay so batches form even with few
robots); the same frames go one robot at a time to a server of the same map with ``max_batch`` 1.
Every answer is bit-identical, each robot's answers come in its own order, A-MuSIC still runs only
each session's active techniques, and a frame that waits past its deadline in a batch queue is
answered STALE, never scored.
"""
from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from service.client import LocalizationClient
from service.config import Settings
from service.serving.pools import TechniquePool
from tests.support.server import RunningServer, build_map, encode_all

TECHS = ["region_drosonet", "sad", "hog"]  # hog's batch scores round differently: never batched
ROBOTS = 16
FRAMES = 24
#: fields of an answer that must not change with batching (latency and timing fields excepted)
SAME = ("seq", "place_index", "place_name", "confidence", "technique", "active", "reselected", "reliable",
        "failed", "dropped_before", "error")


@pytest.fixture(scope="module")
def route(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("batching")
    _, queries = build_map(data_dir, "route", places=40, techniques=tuple(TECHS))
    return data_dir, encode_all(queries, ".jpg")


def _settings(data_dir, **kw) -> Settings:
    return Settings(data_dir=data_dir, max_frame_bytes=400_000, max_frame_pixels=2_000_000, max_frame_age_ms=0,
                    **kw)


def _robot_frames(frames, r: int) -> list[bytes]:
    """Robot ``r`` drives the route from its own starting place (a different sequence per robot)."""
    return [frames[(r * 3 + i) % len(frames)] for i in range(FRAMES)]


def _stream(client, robot: str, frames, method: str = "a_music") -> list[dict]:
    """Each frame sent when the previous one is answered (a robot sending faster has its older
    waiting frames dropped for the newest: answers would then depend on timing)."""
    with client.session(robot, "route", techniques=TECHS, method=method, reset=True) as s:
        return [s.localize(frame) for frame in frames]


def _fields(answer: dict) -> dict:
    return {k: answer.get(k) for k in SAME}


def test_many_concurrent_robots_get_bit_identical_answers_in_their_own_order(route):
    data_dir, frames = route
    robots = {f"robot-{r:02d}": _robot_frames(frames, r) for r in range(ROBOTS)}

    with RunningServer(_settings(data_dir, max_batch=1)) as one:
        key = one.create_key("robot")
        with LocalizationClient(one.grpc_target, key) as client:
            # one robot at a time (robot ids of this server's own: both servers checkpoint into one data dir)
            alone = {robot: _stream(client, f"alone-{robot}", fr) for robot, fr in robots.items()}
        assert all(p["batches"] == 0 for p in one.ctx.pools.stats().values())

    with RunningServer(_settings(data_dir, max_batch=16, max_batch_delay_us=3000, technique_workers=1)) as many:
        key = many.create_key("robot")
        crossover = {}
        for name in ("region_drosonet", "sad"):  # measured at warm-up on this tiny map; every batch here
            pool = many.ctx.pools.thread_pool(name)
            crossover[name] = dict(pool.min_batch).values()
            for technique in list(pool.min_batch):
                pool.min_batch[technique] = 2  # of two or more goes through score_batch
        assert all(crossover.values()), crossover  # the warm-up measured each batched technique
        together: dict[str, list[dict]] = {}
        start = threading.Barrier(ROBOTS)

        def drive(robot):
            with LocalizationClient(many.grpc_target, key) as client:
                start.wait()
                together[robot] = _stream(client, f"together-{robot}", robots[robot])

        threads = [threading.Thread(target=drive, args=(robot,)) for robot in robots]
        for t in threads:
            t.start()
        for t in threads:
            t.join(600)
        stats = many.ctx.pools.stats()

    assert set(together) == set(robots)
    for robot in robots:
        got = together[robot]
        assert [a["seq"] for a in got] == list(range(1, FRAMES + 1))  # this robot's own order
        assert all("place_index" in a for a in got), got
        assert [_fields(a) for a in got] == [_fields(a) for a in alone[robot]], robot
    # batches really went through score_batch for the exact techniques, never for HOG
    for name in ("region_drosonet", "sad"):
        assert stats[name]["batched_frames"] > stats[name]["batches"] > 0, stats[name]
    assert stats["hog"]["batches"] == 0
    # only the active techniques ran: each pool scored exactly the frames whose answer lists it as run
    for name in TECHS:
        ran = sum(name in a["active"] for answers in together.values() for a in answers)
        assert stats[name]["runs"] == ran, (name, stats[name], ran)
    steady = [a for answers in together.values() for a in answers if len(a["active"]) < len(TECHS)]
    assert steady, "no session ever left its selection phase: the active-subset check saw nothing"


def test_a_frame_that_waits_past_its_deadline_in_a_batch_queue_is_stale(route):
    """The one worker thread of RegionDrosoNet's pool is busy for 0.6 s: the frame queued for a
    batch behind it (150 ms deadline) is answered STALE and not stepped; the next one is batched
    and answered."""
    data_dir, frames = route
    settings = _settings(data_dir, max_batch=16, technique_workers=1).model_copy(update={"max_frame_age_ms": 150.0})
    with RunningServer(settings) as srv:
        key = srv.create_key("robot")
        with LocalizationClient(srv.grpc_target, key) as client:
            with client.session("robot-stale", "route", techniques=["region_drosonet"], reset=True) as s:
                first = s.localize(frames[0])
                pool = srv.ctx.pools.thread_pool("region_drosonet")
                blocker = asyncio.run_coroutine_threadsafe(pool.run(lambda: time.sleep(0.6)), srv.loop)
                time.sleep(0.05)
                late = s.localize(frames[1])
                blocker.result(10)
                after = s.localize(frames[2])
            info = client.get_session("robot-stale", "route")
        stats = srv.ctx.pools.stats()["region_drosonet"]
    assert "place_index" in first and "place_index" in after
    assert late["seq"] == 2 and late["error"] == "STALE", late
    assert info.frames == 2
    assert stats["runs"] == 3  # the blocker and two frames: the stale frame was never scored


def test_the_warm_up_measures_where_batches_start_to_pay():
    """A batch-exact technique whose batch kernel costs a fixed 16 lanes is batched only from the
    size where that is cheaper per frame than one by one; an inexact one never (costs on a clock
    the technique advances itself, so nothing here depends on the machine's speed)."""
    from service.serving.technique_process import batch_crossover

    clock = [0.0]

    class Lanes(_Exact):
        def score(self, image):
            clock[0] += 4.0
            return super().score(image)

        def score_batch(self, images):
            clock[0] += 4.0 * max(16, len(images)) / 3  # 16 lanes, each a third of a single frame
            return super().score_batch(images)

    assert batch_crossover(Lanes(), 16, timer=lambda: clock[0]) == 8  # 21.3 for up to 16: 2.7 each from 8
    assert batch_crossover(Lanes(), 4, timer=lambda: clock[0]) == 5  # never within 4 (5.3 each)
    inexact = Lanes()
    inexact.batch_exact = False
    assert batch_crossover(inexact, 16, timer=lambda: clock[0]) == 17


class _Exact:
    """A technique whose batch scores equal its single scores, recording how it was called."""

    batch_exact = True

    def __init__(self):
        self.calls: list[int] = []

    def score(self, image):
        self.calls.append(1)
        return np.full(5, float(image.sum()), np.float32)

    def score_batch(self, images):
        self.calls.append(len(images))
        return np.stack([np.full(5, float(im.sum()), np.float32) for im in images])


def test_a_batch_holds_one_technique_object_and_a_bad_frame_fails_alone():
    """Frames for two map versions (two technique objects) never share a batch; a frame whose decode
    fails gets its own error and the rest of its batch is scored together."""
    from service.serving.frames import FrameRejected

    async def scenario():
        pool = TechniquePool("t", workers=1, queue_limit=64, max_batch=8, max_batch_delay_us=20_000)
        a, b = _Exact(), _Exact()
        pool.min_batch[a] = 2  # as measured at warm-up for a technique whose batches pay from two frames
        try:
            def bad():
                raise FrameRejected("INVALID_IMAGE", "not an image")

            jobs = [pool.score(a, np.full((2, 2), i, np.uint8)) for i in range(3)]
            jobs += [pool.score(b, np.full((2, 2), 9, np.uint8)), pool.score(a, prepare=bad)]
            out = await asyncio.gather(*jobs, return_exceptions=True)
        finally:
            pool.shutdown()
        return a, b, out

    a, b, out = asyncio.run(scenario())
    assert [float(o[0]) for o in out[:4]] == [0.0, 4.0, 8.0, 36.0]
    assert isinstance(out[4], FrameRejected)
    assert a.calls == [3] and b.calls == [1]
