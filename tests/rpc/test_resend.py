"""A frame re-sent with the same seq and timestamp (a client failing over after losing its answer) is
answered from the session's last answer, not stepped twice; any other frame is stepped."""
from __future__ import annotations

from service.client import LocalizationClient, StreamSession
from service.config import Settings
from service.store import ModelsStore
from service.vpr.datasets import synthetic_route
from tests.support.server import RunningServer, encode_all


def test_a_resent_frame_is_not_stepped_twice(tmp_path, monkeypatch):
    monkeypatch.setenv("VPRLOC_JOBS_EMBEDDED", "0")
    refs, queries = synthetic_route(12, seed=0)
    store = ModelsStore(tmp_path)
    info = store.create_version("route", [(f"p{i:04d}.png", b) for i, b in enumerate(encode_all(refs))])
    store.train_version("route", info.version, techniques=("hog",), seed=0)
    frames = encode_all(queries, ".png")
    with RunningServer(Settings(data_dir=tmp_path)) as srv, LocalizationClient(srv.grpc_target, srv.create_key()) as c:
        first = StreamSession(c.stub, c.metadata, "robot-r", "route", reset=True)
        first.send(frames[0], seq=1, timestamp=1000.5)
        a = first.receive()
        first.close()
        again = StreamSession(c.stub, c.metadata, "robot-r", "route", resume=True)  # resumed
        assert again.info["resumed"] and again.info["frames"] == 1
        again.send(frames[0], seq=1, timestamp=1000.5)  # the same frame, re-sent
        b = again.receive()
        assert {k: v for k, v in b.items() if k != "dropped_before"} == {k: v for k, v in a.items()
                                                                           if k != "dropped_before"}
        assert c.get_session("robot-r", "route").frames == 1  # not stepped again
        again.send(frames[0], seq=1, timestamp=1001.0)  # same seq, another frame: stepped
        again.receive()
        assert c.get_session("robot-r", "route").frames == 2
        again.close()
