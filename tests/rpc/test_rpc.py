"""The gRPC server end to end over loopback: a real server, the real client, real image bytes."""
from __future__ import annotations

import zlib

import cv2
import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from service.client import LocalizationClient, encode_frame
from service.config import Settings
from service.rpc.gen.vprloc.v1 import localization_pb2 as pb
from service.store import ModelsStore
from tests.support.server import RunningServer, build_map, encode_all
from tests.support.waits import wait_for


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("data")
    refs, queries = build_map(data_dir, "route", places=40)
    return data_dir, refs, queries


@pytest.fixture(scope="module")
def server(trained):
    data_dir, _, _ = trained
    settings = Settings(data_dir=data_dir, max_frame_bytes=200_000, max_frame_pixels=2_000_000, session_ttl_s=60)
    with RunningServer(settings) as srv:
        srv.key = srv.create_key("robot")
        yield srv


@pytest.fixture
def client(server):
    with LocalizationClient(server.grpc_target, server.key) as c:
        yield c


def test_stream_localizes_the_route(server, client, trained):
    _, _, queries = trained
    frames = encode_all(queries, ".jpg")
    with client.session("robot-a", "route", reset=True) as session:
        assert session.info["n_places"] == 40 and not session.info["resumed"]
        assert set(session.info["techniques"]) == {"region_drosonet", "hog", "sad"}
        answers = [session.localize(f) for f in frames]
    assert [a["seq"] for a in answers] == list(range(1, 41))
    correct = np.mean([abs(a["place_index"] - i) <= 1 for i, a in enumerate(answers)])
    assert correct >= 0.6, correct
    last = answers[-1]
    assert last["place_name"] == f"p{last['place_index']:04d}.png"
    assert last["technique"] in last["active"] and last["latency_ms"] > 0
    assert all(a["dropped_before"] == 0 for a in answers)


def test_a_music_runs_only_the_wanted_techniques(server, client, trained):
    """After the first selection A-MuSIC keeps a subset: the pools run fewer technique evaluations."""
    _, _, queries = trained
    pools = server.ctx.pools
    before = {n: s["runs"] for n, s in pools.stats().items()}
    frames = encode_all(queries, ".jpg")
    with client.session("robot-subset", "route", reset=True) as session:
        answers = [session.localize(f) for f in frames]
    after = {n: s["runs"] for n, s in pools.stats().items()}
    runs = sum(after[n] - before.get(n, 0) for n in after)
    # every frame ran at least one technique, never more than all three
    assert len(frames) <= runs <= 3 * len(frames)
    steady = [a for a in answers[30:] if not a["reselected"]]
    if steady:  # on frames outside a (re-)selection stage only the active subset runs
        assert runs < 3 * len(frames)


def test_raw_grayscale_frames(client, trained):
    """A reference image sent as raw grayscale bytes is recognised as its own place."""
    _, refs, _ = trained
    gray = cv2.cvtColor(refs[5], cv2.COLOR_BGR2GRAY)
    with client.session("robot-raw", "route", method="single", techniques=["hog"], reset=True) as session:
        answer = session.localize(gray)
        # a bad frame in a one-technique session is its own error and the stream goes on
        bad = session.localize(b"not an image")
        again = session.localize(gray)
    assert "error" not in answer and answer["place_index"] == 5
    assert bad["error"] == "INVALID_IMAGE"
    assert again["place_index"] == 5


def test_bad_frames_get_errors_and_the_stream_goes_on(client, trained):
    _, _, queries = trained
    good = encode_all(queries[:1], ".png")[0]
    with client.session("robot-bad", "route", reset=True) as session:
        bad_cases = {
            "INVALID_IMAGE": b"this is not an image at all",
            "EMPTY": b"",
            "TOO_LARGE": b"\xff\xd8" + b"\x00" * 300_000,
        }
        for code, payload in bad_cases.items():
            answer = session.localize(payload)
            assert answer["error"] == code, answer
        truncated = session.localize(good[: len(good) // 2])
        assert truncated["error"] == "INVALID_IMAGE"
        # a PNG whose header declares 30000 x 30000 pixels is refused before decoding
        huge = bytearray(cv2.imencode(".png", np.zeros((8, 8), np.uint8))[1].tobytes())
        huge[16:24] = (30000).to_bytes(4, "big") + (30000).to_bytes(4, "big")
        huge[29:33] = zlib.crc32(bytes(huge[12:29])).to_bytes(4, "big")  # a valid header: the size is the lie
        assert session.localize(bytes(huge))["error"] == "TOO_LARGE"
        huge[29] ^= 0xFF  # a broken header checksum: unreadable, never decoded either
        assert session.localize(bytes(huge))["error"] == "INVALID_IMAGE"
        # raw frames with the wrong shape
        session._requests.put(pb.LocalizeRequest(frame=pb.Frame(seq=99, raw=pb.RawImage(width=10, height=10, data=b"x" * 7))))
        assert session.receive()["error"] == "INVALID_SHAPE"
        session._requests.put(pb.LocalizeRequest(frame=pb.Frame(seq=100, raw=pb.RawImage(width=3000, height=3000, data=b""))))
        assert session.receive()["error"] == "TOO_LARGE"
        answer = session.localize(good)
        assert "error" not in answer and answer["place_index"] >= 0


def _open_error(client, **open_kw) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as info:
        client.session(**open_kw)
    return info.value


def test_unknown_map_is_not_found(client):
    err = _open_error(client, robot_id="r", map_id="no-such-map")
    assert err.code() == grpc.StatusCode.NOT_FOUND and "no-such-map" in err.details()


def test_unknown_version_is_not_found(client):
    err = _open_error(client, robot_id="r", map_id="route", map_version=99)
    assert err.code() == grpc.StatusCode.NOT_FOUND


def test_map_still_training_is_failed_precondition(server, client, trained):
    _, refs, _ = trained
    store = ModelsStore(server.settings.data_dir)
    store.create_version("untrained", [(f"{i}.png", b) for i, b in enumerate(encode_all(refs[:5]))])
    err = _open_error(client, robot_id="r", map_id="untrained")
    assert err.code() == grpc.StatusCode.FAILED_PRECONDITION


def test_unknown_technique_is_invalid_argument(client):
    err = _open_error(client, robot_id="r", map_id="route", techniques=["netvlad"])
    assert err.code() == grpc.StatusCode.INVALID_ARGUMENT and "netvlad" in err.details()


@pytest.mark.parametrize("key,code", [
    (None, grpc.StatusCode.UNAUTHENTICATED),
    ("vprloc_wrongwrongwrongwrongwrongwrongwrongwrongwro", grpc.StatusCode.UNAUTHENTICATED),
    ("garbage", grpc.StatusCode.UNAUTHENTICATED),
])
def test_missing_or_invalid_key_fails_the_stream(server, key, code):
    with LocalizationClient(server.grpc_target, key) as c:
        with pytest.raises(grpc.RpcError) as info:
            c.session(robot_id="r", map_id="route")
    assert info.value.code() == code


def test_revoked_key_is_refused(server):
    key = server.create_key("robot")
    server.ctx.keys.revoke(key)
    with LocalizationClient(server.grpc_target, key) as c:
        with pytest.raises(grpc.RpcError) as info:
            c.session(robot_id="r", map_id="route")
    assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED


def test_without_auth_every_caller_is_the_local_admin(trained):
    """--no-auth: calls without a key are served, and their sessions belong to the local admin."""
    data_dir, _, queries = trained
    from service.auth import AUTH_DISABLED

    with RunningServer(Settings(data_dir=data_dir, auth=False)) as srv, LocalizationClient(srv.grpc_target) as c:
        with c.session("robot-noauth", "route", reset=True, techniques=["hog"], method="single") as s:
            assert "error" not in s.localize(encode_all(queries[:1], ".jpg")[0])
        assert c.get_session("robot-noauth", "route").frames == 1
        session = srv.ctx.sessions.get("robot-noauth", "route", caller=AUTH_DISABLED)
        assert (session.owner_key_id, session.owner_prefix) == (AUTH_DISABLED.key_id, AUTH_DISABLED.prefix)


def test_health_overall_and_per_map(server, client):
    with client.session("robot-h", "route") as _:
        pass
    channel = grpc.insecure_channel(server.grpc_target)
    stub = health_pb2_grpc.HealthStub(channel)
    assert stub.Check(health_pb2.HealthCheckRequest(service="")).status == health_pb2.HealthCheckResponse.SERVING
    server.call(server.ctx.grpc.refresh_map_health())
    resp = stub.Check(health_pb2.HealthCheckRequest(service="vprloc.map.route"))
    assert resp.status == health_pb2.HealthCheckResponse.SERVING
    channel.close()


def test_reflection_lists_the_service(server):
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    channel = grpc.insecure_channel(server.grpc_target)
    stub = reflection_pb2_grpc.ServerReflectionStub(channel)
    responses = stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]))
    names = [s.name for s in next(responses).list_services_response.service]
    assert "vprloc.v1.Localization" in names
    channel.close()


def test_the_client_starts_fresh_unless_asked_to_resume_as_vprloc_localize_does(client, trained):
    """The Python client and `vprloc localize` agree (issue 26): a second run of a robot starts a new
    sequence, so its first answers are not the previous run's last place; ``resume=True`` continues."""
    from service.cli import build_parser

    _, _, queries = trained
    frames = encode_all(queries[:4], ".jpg")
    with client.session("robot-fresh", "route") as s:
        for f in frames[:3]:
            s.localize(f)
    with client.session("robot-fresh", "route") as s:
        assert not s.info["resumed"] and s.info["frames"] == 0
        s.localize(frames[0])
    with client.session("robot-fresh", "route", resume=True) as s:
        assert s.info["resumed"] and s.info["frames"] == 1
    localize = build_parser().parse_args(["localize", "--map", "m", "--query", "q"])
    assert localize.resume is False  # `vprloc localize` resumes only with --resume


def test_reconnect_resumes_the_sequence(client, trained):
    _, _, queries = trained
    frames = encode_all(queries[:6], ".jpg")
    with client.session("robot-resume", "route", reset=True) as s:
        for f in frames[:3]:
            s.localize(f)
        first_id = s.info["session_id"]
    with client.session("robot-resume", "route", resume=True) as s:
        assert s.info["resumed"] and s.info["session_id"] == first_id and s.info["frames"] == 3
        s.localize(frames[3])
    info = client.get_session("robot-resume", "route")
    assert info.frames == 4
    assert client.reset_session("robot-resume", "route").frames == 0


def test_localize_once(client, trained):
    _, refs, _ = trained
    answer = client.localize_once("robot-once", "route", encode_all(refs[7:8], ".png")[0],
                                  techniques=["sad"], method="single")
    assert answer["place_index"] == 7


def test_get_unknown_session_is_not_found(client):
    with pytest.raises(grpc.RpcError) as info:
        client.get_session("nobody", "route")
    assert info.value.code() == grpc.StatusCode.NOT_FOUND


def test_a_client_faster_than_the_server_gets_drops_not_a_queue(server, client, trained):
    """Send 150 frames without waiting: the server keeps at most one waiting frame per stream,
    drops the rest (newest wins) and says how many in the next answer."""
    _, _, queries = trained
    frames = encode_all(queries, ".jpg")
    with client.session("robot-flood", "route", reset=True, techniques=["cohog"] if False else ["hog", "sad"]) as s:
        for i in range(150):
            s.send(frames[i % len(frames)])
        s._requests.put(pb.LocalizeRequest(frame=encode_frame(frames[0], 151)))
        answers = []
        while True:
            a = s.receive()
            answers.append(a)
            if a["seq"] == 151:
                break
    dropped = sum(a["dropped_before"] for a in answers)
    assert len(answers) + dropped == 151
    assert dropped > 0
    assert client.get_session("robot-flood", "route").dropped_frames == dropped


def test_stubs_are_not_stale(tmp_path):
    from service.rpc import codegen

    for path in codegen.generate(tmp_path):
        committed = codegen.GEN / path.relative_to(tmp_path)
        assert committed.exists(), f"{committed} is missing: run python -m service.rpc.codegen"
        assert committed.read_text() == path.read_text(), f"{committed} is stale: run python -m service.rpc.codegen"


def test_graceful_shutdown_answers_accepted_frames_and_sessions_resume_after_restart(trained, tmp_path):
    data_dir, _, queries = trained
    frames = encode_all(queries[:10], ".jpg")
    settings = Settings(data_dir=data_dir, session_ttl_s=60)
    with RunningServer(settings) as srv:
        key = srv.create_key("robot")
        with LocalizationClient(srv.grpc_target, key) as c:
            s = c.session("robot-restart", "route", reset=True)
            for f in frames[:5]:
                assert "error" not in s.localize(f)
            srv.stop()  # health NOT_SERVING, drain, save sessions
            with pytest.raises(grpc.RpcError) as info:
                s.localize(frames[5])
            assert info.value.code() == grpc.StatusCode.UNAVAILABLE
    with RunningServer(settings) as srv:
        with LocalizationClient(srv.grpc_target, key) as c:
            with c.session("robot-restart", "route", resume=True) as s:
                assert s.info["resumed"] and s.info["frames"] == 5
                assert "error" not in s.localize(frames[5])


def test_prometheus_metrics_and_structured_logs(server, client, trained, capsys):
    import json as _json
    import logging

    import httpx

    from service import logs

    _, _, queries = trained
    records = []
    handler = logging.Handler()
    handler.emit = lambda record: records.append(logs.JsonFormatter().format(record))
    logging.getLogger("vprloc.rpc").addHandler(handler)
    logging.getLogger("vprloc.rpc").setLevel(logging.INFO)
    try:
        with client.session("robot-metrics", "route", reset=True) as s:
            s.localize(encode_all(queries[:1], ".jpg")[0])
    finally:
        logging.getLogger("vprloc.rpc").removeHandler(handler)
    operator = server.create_key("operator")
    text = httpx.get(f"{server.http_url}/metrics", headers={"authorization": f"Bearer {operator}"}).text
    assert 'vprloc_frames_total{map="route",outcome="answered"}' in text
    assert "vprloc_frame_latency_seconds_bucket" in text and "vprloc_active_sessions" in text
    assert "vprloc_models_loaded" in text and "vprloc_dropped_frames_total" in text or "vprloc_open_streams" in text
    opened = [_json.loads(r) for r in records if "stream opened" in r]
    assert opened and opened[-1]["robot_id"] == "robot-metrics" and opened[-1]["map_id"] == "route"
    assert opened[-1]["session_id"]


def test_new_version_swaps_in_without_breaking_open_streams(trained, tmp_path):
    """A newer version trained on the data dir is picked up by the server: open streams keep theirs,
    new sessions get it; a newer version whose artifact is corrupt leaves the old one serving."""
    import shutil

    data_dir, refs, queries = trained
    local = tmp_path / "data"
    shutil.copytree(data_dir, local)
    frames = encode_all(queries[:12], ".jpg")
    settings = Settings(data_dir=local, version_watch_s=0.3)
    store = ModelsStore(local)
    upload = [(f"p{i:04d}.png", b) for i, b in enumerate(encode_all(refs))]
    with RunningServer(settings) as srv:
        key = srv.create_key("robot")
        with LocalizationClient(srv.grpc_target, key) as c:
            with c.session("robot-swap", "route", reset=True) as s:
                assert s.info["map_version"] == 1
                for f in frames[:4]:
                    assert "error" not in s.localize(f)
                v2 = store.create_version("route", upload).version
                store.train_version("route", v2, techniques=("hog", "sad"))
                def swapped():  # the event: the watcher swapped v2 in; the open stream keeps answering meanwhile
                    assert "error" not in s.localize(frames[4])
                    return srv.ctx.registry.current_version("route") == v2

                wait_for(swapped, "the server never swapped v2 in")
                for f in frames[5:]:
                    answer = s.localize(f)
                    assert "error" not in answer
                assert c.get_session("robot-swap", "route").map_version == 1
            with c.session("robot-new", "route") as s2:
                assert s2.info["map_version"] == v2 and set(s2.info["techniques"]) == {"hog", "sad"}
            # a corrupt newer version: the server keeps serving v2
            v3 = store.create_version("route", upload).version
            store.train_version("route", v3, techniques=("sad",))
            artifact = next((local / "maps" / "route" / f"v{v3}" / "artifacts").glob("*.safetensors"))
            artifact.write_bytes(artifact.read_bytes()[:100])
            # the event: the registry tried v3 and recorded why it failed
            wait_for(lambda: srv.ctx.registry.last_error("route"), "the registry never tried the corrupt v3")
            assert srv.ctx.registry.current_version("route") == v2
            with c.session("robot-after", "route") as s3:
                assert s3.info["map_version"] == v2
                assert "error" not in s3.localize(frames[0])
