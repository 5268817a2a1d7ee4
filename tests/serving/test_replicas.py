"""Two real `vprloc serve` processes on one PostgreSQL, one Redis and one models store.

- A robot streams the corridor route (real data) through replica 1; replica 1 is killed with SIGKILL
  mid-route; the client fails over to replica 2, which resumes the sequence from the shared session
  store: R@1 over the route within 0.01 of a run without the kill, every frame answered.
- Two replicas never step one robot's session at once: while one streams it, the other refuses it
  (UNAVAILABLE), also when both are asked at the same moment; once the stream ends the other resumes it.
"""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import httpx
import pytest

from service.auth import KeyStore
from service.client import LocalizationClient
from service.db import make_engine, migrate, session_factory
from service.serving.redis_store import RedisSessionStore, load_secret
from service.serving.sessions import scoped_robot_id
from service.vpr.metrics import GroundTruth
from tests.support import shared_data
from tests.support.isolation import redis_key_prefix, test_redis_url
from tests.support.waits import wait_for

REPO = Path(__file__).resolve().parents[2]
REDIS_URL = test_redis_url()  # VPRLOC_TEST_REDIS_URL, never db 0
LEASE_MS = 1000


@pytest.fixture(scope="module")
def corridor_map(tmp_path_factory):
    """A models store holding the corridor's reference traversal, trained with the default techniques."""
    corridor = shared_data("corridor")
    from service.store import ModelsStore

    data_dir = tmp_path_factory.mktemp("replicas") / "models"
    store = ModelsStore(data_dir)
    refs = sorted((corridor / "reference").iterdir())
    info = store.create_version("corridor", [(p.name, p.read_bytes()) for p in refs])
    store.train_version("corridor", info.version, seed=0)
    queries = [p.read_bytes() for p in sorted((corridor / "query").iterdir())]
    return data_dir, queries, GroundTruth.from_json(corridor / "ground_truth.json")


@pytest.fixture(scope="module")
def prefix():
    """A Redis key prefix of this module's own (its replicas are shared by its tests), deleted afterwards."""
    store = RedisSessionStore(REDIS_URL, prefix=redis_key_prefix())
    if not store.ping():
        pytest.skip(f"no Redis at {REDIS_URL} (set VPRLOC_TEST_REDIS_URL)")
    yield store.prefix
    store.clear()
    store.close()


class Replica:
    """`vprloc serve --session-store redis://...` as a child process on free ports."""

    def __init__(self, data_dir: Path, database_url: str, prefix: str, log: Path):
        env = {**os.environ, "PYTHONPATH": str(REPO), "VPRLOC_JOBS_EMBEDDED": "0",
               "VPRLOC_SESSION_STORE_PREFIX": prefix, "VPRLOC_SESSION_LEASE_MS": str(LEASE_MS),
               "VPRLOC_VERSION_WATCH_S": "1"}
        self.log = open(log, "w")
        self.process = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--data-dir", str(data_dir), "--database-url",
             database_url, "--grpc-port", "0", "--http-port", "0", "--session-store", REDIS_URL],
            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=self.log, text=True)
        line = self.process.stdout.readline()
        assert "vprloc serving" in line, f"vprloc serve exited ({self.process.poll()}): see {log}"
        self.target = re.search(r"gRPC (\S+:\d+)", line).group(1)
        self.http_url = re.search(r"HTTP (http://\S+:\d+)", line).group(1)

    def wait_ready(self) -> None:
        """Until /api/v1/health/ready answers 200 (the corridor map loaded and warmed), failing if it exits."""
        wait_for(lambda: httpx.get(f"{self.http_url}/api/v1/health/ready", timeout=30).status_code == 200,
                 "replica never became ready", alive=lambda: self.process.poll() is None)

    def kill(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(10)

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(30)
            except subprocess.TimeoutExpired:
                self.kill()
        self.log.close()


@pytest.fixture(scope="module")
def robot_key(module_postgres_url):
    migrate(module_postgres_url)
    engine = make_engine(module_postgres_url)
    try:
        return KeyStore(session_factory(engine)).create("robot", "replica test")[0]
    finally:
        engine.dispose()


@pytest.fixture(scope="module")
def replica_pair(corridor_map, module_postgres_url, prefix, robot_key, tmp_path_factory):
    """Two replicas shared by the module's tests (each start loads and warms the corridor map: the
    costly part); a test that kills or drains one gets it replaced before the next test (``replicas``)."""
    data_dir, logs = corridor_map[0], tmp_path_factory.mktemp("replica-logs")
    pair: list[Replica] = []
    started = []

    def start(i: int) -> Replica:
        replica = Replica(data_dir, module_postgres_url, prefix, logs / f"replica{i}-{len(started)}.log")
        started.append(replica)
        return replica

    try:
        yield pair, start
    finally:
        for replica in started:
            replica.stop()


@pytest.fixture
def replicas(replica_pair, robot_key):
    """Two live replicas serving corridor v1 (one a test killed or drained before is replaced first)."""
    pair, start = replica_pair
    fresh = []
    for i in (0, 1):
        if i == len(pair):
            pair.append(start(i + 1))
            fresh.append(pair[i])
        elif pair[i].process.poll() is not None:
            pair[i].stop()
            pair[i] = start(i + 1)
            fresh.append(pair[i])
    for replica in fresh:
        replica.wait_ready()
    for replica in pair:  # a version a test trained and deleted is gone: both serve v1 again
        wait_for(lambda r=replica: _served_version(r, robot_key) == 1, "replica never went back to v1",
                 alive=lambda r=replica: r.process.poll() is None)
    yield list(pair), robot_key


def _served_version(replica: Replica, key: str) -> int:
    maps = httpx.get(f"{replica.http_url}/api/v1/health/maps", headers={"authorization": f"Bearer {key}"},
                     timeout=30).json()
    return maps["maps"]["corridor"]["version"]


def stream(client: LocalizationClient, robot: str, queries, kill_after: int | None = None, replica=None):
    """Every query through one session; with ``kill_after`` the replica dies after that many answers."""
    answers = []
    with client.session(robot, "corridor", reset=True) as session:
        for i, frame in enumerate(queries):
            if kill_after is not None and i == kill_after:
                replica.kill()
            answers.append(session.localize(frame))
        return answers, getattr(session, "failovers", [])


def recall(answers, gt: GroundTruth) -> float:
    return sum(gt.is_correct(q, a.get("place_index", -1)) for q, a in enumerate(answers)) / len(answers)


@pytest.mark.realdata
def test_a_robot_survives_losing_its_replica(replicas, corridor_map, tmp_path):
    (one, two), key = replicas
    _, queries, gt = corridor_map
    with LocalizationClient([one.target, two.target], key) as client:
        reference, moves = stream(client, "robot-nokill", queries)
        assert moves == [] and client.current == 0
        kill_after = len(queries) // 2
        t0 = time.monotonic()
        answers, moves = stream(client, "robot-killed", queries, kill_after=kill_after, replica=one)
        elapsed = time.monotonic() - t0
    assert one.process.returncode == -signal.SIGKILL
    assert all("error" not in a for a in reference + answers), [a for a in answers if "error" in a]
    lost = len(queries) - len(answers)
    r1_ref, r1_kill = recall(reference, gt), recall(answers, gt)
    agree = sum(a["place_index"] == b["place_index"] for a, b in zip(reference, answers))
    move = moves[0]
    result = {"frames": len(queries), "killed_after": kill_after, "frames_lost": lost, "r1_no_kill": r1_ref,
              "r1_killed": r1_kill, "same_answer": agree, "failover_seconds": round(move["seconds"], 3),
              "resumed": move["resumed"], "frames_kept": move["frames"], "route_seconds": round(elapsed, 2)}
    print("\nreplica failover on the corridor route:", json.dumps(result))
    assert len(moves) == 1 and move["to"] == two.target and move["seq"] == kill_after + 1
    assert move["resumed"] and move["frames"] == kill_after  # the sequence state came along, every frame of it
    assert lost == 0
    assert abs(r1_kill - r1_ref) <= 0.01
    assert agree == len(queries)  # replica 1 wrote every answered frame: the sequence continues exactly


@pytest.mark.realdata
def test_two_replicas_never_step_one_session_at_once(replicas, corridor_map):
    (one, two), key = replicas
    _, queries, _ = corridor_map
    with LocalizationClient(one.target, key) as c1, LocalizationClient(two.target, key) as c2:
        holding = c1.session("robot-x", "corridor", reset=True)
        for frame in queries[:3]:
            assert "error" not in holding.localize(frame)
        with pytest.raises(grpc.RpcError) as refused:  # replica 1 keeps renewing its lease meanwhile
            c2.session("robot-x", "corridor")
        assert refused.value.code() == grpc.StatusCode.UNAVAILABLE
        assert "another server replica" in refused.value.details()
        assert "error" not in holding.localize(queries[3])  # the holder's stream went on undisturbed

        # both replicas asked for one new robot at the same moment: one streams it, the other refuses
        barrier, outcomes = threading.Barrier(2), {}

        def race(name, client):
            barrier.wait()
            try:
                with client.session("robot-y", "corridor", reset=True) as s:
                    outcomes[name] = [s.localize(f) for f in queries[:5]]
                    barrier_done.wait(60)
            except grpc.RpcError as exc:
                outcomes[name] = exc.code()
                barrier_done.set()

        barrier_done = threading.Event()
        threads = [threading.Thread(target=race, args=(n, c)) for n, c in (("one", c1), ("two", c2))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        streamed = [n for n, o in outcomes.items() if isinstance(o, list)]
        assert len(streamed) == 1 and len(outcomes) == 2, outcomes
        other = "two" if streamed[0] == "one" else "one"
        assert outcomes[other] == grpc.StatusCode.UNAVAILABLE

        holding.close()  # the stream's end writes the session and gives the lease up
        moved = c2.session("robot-x", "corridor", resume=True)
        assert moved.info["resumed"] and moved.info["frames"] == 4
        moved.close()


@pytest.mark.realdata
def test_a_draining_replica_hands_its_robots_over_at_once(replicas, corridor_map):
    """SIGTERM: the replica stops reading, answers what it took, ends the stream UNAVAILABLE and gives
    the lease up, so the robot resumes on the other replica with nothing lost or repeated."""
    (one, two), key = replicas
    _, queries, gt = corridor_map
    with LocalizationClient([one.target, two.target], key) as client:
        reference, _ = stream(client, "robot-ref", queries)
        answers = []
        with client.session("robot-drained", "corridor", reset=True) as session:
            for i, frame in enumerate(queries):
                if i == 30:
                    one.process.send_signal(signal.SIGTERM)
                answers.append(session.localize(frame))
            moves = session.failovers
    assert one.process.wait(60) == 0  # a clean, drained exit
    assert len(moves) == 1 and moves[0]["to"] == two.target and moves[0]["resumed"]
    assert moves[0]["frames"] == moves[0]["seq"] - 1  # every answered frame came along, none twice
    assert [a["place_index"] for a in answers] == [a["place_index"] for a in reference]
    print(f"\ndrain: moved at frame {moves[0]['seq']} after {moves[0]['seconds']:.2f} s; "
          f"R@1 {recall(answers, gt):.3f} (no drain {recall(reference, gt):.3f})")


@pytest.mark.realdata
def test_a_version_trained_into_the_shared_store_is_served_by_every_replica(replicas, corridor_map):
    """A new version written to the models store both replicas mount: each replica's version watcher
    swaps it in for new sessions, while a stream opened on the old version goes on with it."""
    (one, two), key = replicas
    data_dir, queries, _ = corridor_map
    from service.store import ModelsStore

    with LocalizationClient(one.target, key) as c1, LocalizationClient(two.target, key) as c2:
        old = c1.session("robot-old", "corridor", reset=True)
        assert old.info["map_version"] == 1 and "error" not in old.localize(queries[0])
        store = ModelsStore(data_dir)
        refs = sorted((shared_data("corridor") / "reference").iterdir())
        info = store.create_version("corridor", [(p.name, p.read_bytes()) for p in refs])
        try:
            store.train_version("corridor", info.version, techniques=("hog", "sad"), seed=0)
            _served_by_both(one, two, c1, c2, old, key, info.version, queries)
        finally:
            old.close()
            store.delete_version("corridor", info.version)  # the module's other tests serve v1


def _served_by_both(one, two, c1, c2, old, key, version, queries):
    """Both replicas report ``version`` and open new sessions on it; ``old`` streams on."""
    for replica in (one, two):  # each watcher picks it up (VPRLOC_VERSION_WATCH_S, 1 s here)
        def serves(replica=replica):
            return _served_version(replica, key) == version

        wait_for(serves, f"replica never served version {version}", alive=lambda r=replica: r.process.poll() is None)
    for frame in queries[1:4]:
        assert "error" not in old.localize(frame)  # the open stream kept its version
    for client in (c1, c2):
        with client.session("robot-new", "corridor", reset=True) as new:
            assert new.info["map_version"] == version and new.info["techniques"] == ["hog", "sad"]
            assert "error" not in new.localize(queries[0])


@pytest.mark.realdata
def test_vprloc_localize_with_two_addresses_survives_a_killed_replica(replicas, corridor_map, prefix, tmp_path,
                                                                       module_postgres_url):
    (one, two), key = replicas
    engine = make_engine(module_postgres_url)
    try:  # the store names a robot within its key (service.serving.sessions.scoped_robot_id)
        stored_as = scoped_robot_id(KeyStore(session_factory(engine)).verify(key).key_id, "cli-robot")
    finally:
        engine.dispose()
    _, queries, gt = corridor_map
    corridor = shared_data("corridor")
    with LocalizationClient(two.target, key) as client:
        reference, _ = stream(client, "robot-ref", queries)
    out = tmp_path / "answers.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "localize", "--map", "corridor", "--query", str(corridor / "query"),
         "--grpc", f"{one.target},{two.target}", "--key", key, "--robot-id", "cli-robot", "--json", str(out),
         "--ground-truth", str(corridor / "ground_truth.json")],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)}, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True)
    store = RedisSessionStore(REDIS_URL, prefix=prefix, secret=load_secret(corridor_map[0]))  # the replicas' key
    try:
        def quarter():  # a quarter of the route answered (and written) through replica 1
            got = store.fetch(stored_as, "corridor")
            return got is not None and got[0].frames >= 25

        def frames():
            got = store.fetch(stored_as, "corridor")
            return got[0].frames if got else 0

        wait_for(quarter, "the CLI never got a quarter through", progress=frames, alive=lambda: proc.poll() is None,
                 interval=0.01)
        one.kill()
    finally:
        store.close()
    stdout, rest = proc.communicate(timeout=300)
    assert proc.returncode == 0, rest
    assert one.process.returncode == -signal.SIGKILL
    moved = [line for line in rest.splitlines() if "failed; resumed on" in line]
    assert len(moved) == 1 and two.target in moved[0], rest
    assert "111/111 frames answered" in stdout
    r1 = float(stdout.strip().splitlines()[-1].split()[-1])
    frames = json.loads(out.read_text())["frames"]
    assert len(frames) == len(queries) and all("error" not in f for f in frames)
    differ = sum(f["place_index"] != a["place_index"] for f, a in zip(frames, reference))
    # The kill comes the moment replica 1 has written frame 25, so it may die after writing a frame and
    # before answering it: the client re-sends that frame with its seq and timestamp, and replica 2
    # answers it from the stored last answer instead of stepping it twice.
    assert differ == 0
    assert abs(r1 - recall(reference, gt)) <= 0.01
    print(f"\nvprloc localize across a SIGKILL: {moved[0].strip()}; R@1 {r1:.3f} "
          f"(no kill {recall(reference, gt):.3f}); {differ} of {len(frames)} answers differ from the no-kill run")
