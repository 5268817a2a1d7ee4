"""Sessions belong to the API key that opened them: a real server, real keys, the real client.

Another non-admin key gets PERMISSION_DENIED (one line) for every way into a robot's session:
opening or resuming it, opening it with ``reset``, LocalizeOnce on it, GetSession, ResetSession;
the owner's session is untouched afterwards. Admin keys may read and reset it (the owner stays).
A session restored after a restart keeps its owner.
"""
from __future__ import annotations

import grpc
import pytest

from service.client import LocalizationClient
from service.config import Settings
from tests.security import quick_map
from tests.support.server import RunningServer

pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    data_dir = tmp_path_factory.mktemp("data")
    return data_dir, quick_map(data_dir)[:8]


@pytest.fixture(scope="module")
def server(trained):
    data_dir, _ = trained
    with RunningServer(Settings(data_dir=data_dir, session_ttl_s=120)) as srv:
        srv.keys = {name: srv.create_key(scope) for name, scope in
                    (("owner", "robot"), ("other", "robot"), ("operator", "operator"), ("admin", "admin"))}
        yield srv


def _client(server, name):
    return LocalizationClient(server.grpc_target, server.keys[name])


def _denied(call) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as info:
        call()
    err = info.value
    assert err.code() == grpc.StatusCode.PERMISSION_DENIED, (err.code(), err.details())
    assert "\n" not in err.details() and "another API key" in err.details()
    return err


def test_another_key_cannot_open_resume_reset_or_read_a_robots_session(server, trained):
    _, frames = trained
    with _client(server, "owner") as owner:
        with owner.session("robot-7", "route", reset=True) as s:
            for f in frames[:4]:
                assert "error" not in s.localize(f)
            sid = s.info["session_id"]
        for name in ("other", "operator"):
            with _client(server, name) as intruder:
                _denied(lambda: intruder.session("robot-7", "route", resume=True))  # resume
                _denied(lambda: intruder.session("robot-7", "route", reset=True))  # wipe
                _denied(lambda: intruder.localize_once("robot-7", "route", frames[0]))
                _denied(lambda: intruder.get_session("robot-7", "route"))
                _denied(lambda: intruder.reset_session("robot-7", "route"))
        # nothing of the owner's session changed
        info = owner.get_session("robot-7", "route")
        assert info.session_id == sid and info.frames == 4
        with owner.session("robot-7", "route", resume=True) as s:
            assert s.info["resumed"] and s.info["session_id"] == sid and s.info["frames"] == 4
            assert "error" not in s.localize(frames[4])


def test_a_stream_in_progress_cannot_be_taken_over(server, trained):
    """While the owner streams, another key's open of the same robot is refused and the owner's
    stream goes on."""
    _, frames = trained
    with _client(server, "owner") as owner, _client(server, "other") as intruder:
        with owner.session("robot-live", "route", reset=True) as s:
            assert "error" not in s.localize(frames[0])
            _denied(lambda: intruder.session("robot-live", "route", reset=True))
            assert "error" not in s.localize(frames[1])
            assert owner.get_session("robot-live", "route").frames == 2


def test_admin_may_read_and_reset_and_the_owner_keeps_the_session(server, trained):
    _, frames = trained
    with _client(server, "owner") as owner, _client(server, "admin") as admin:
        with owner.session("robot-adm", "route", reset=True) as s:
            for f in frames[:3]:
                s.localize(f)
        assert admin.get_session("robot-adm", "route").frames == 3
        assert admin.reset_session("robot-adm", "route").frames == 0
        with admin.session("robot-adm", "route", resume=True) as s:  # an admin may also stream on it
            assert s.info["resumed"]
        # the owner still owns it; another robot key still may not
        with owner.session("robot-adm", "route", resume=True) as s:
            assert s.info["resumed"]
        with _client(server, "other") as intruder:
            _denied(lambda: intruder.get_session("robot-adm", "route"))


def test_each_key_keeps_its_own_robot_ids(server, trained):
    _, frames = trained
    with _client(server, "owner") as a, _client(server, "other") as b:
        with a.session("robot-a", "route", reset=True) as s:
            s.localize(frames[0])
        with b.session("robot-b", "route", reset=True) as s:
            s.localize(frames[0])
            s.localize(frames[1])
        assert a.get_session("robot-a", "route").frames == 1
        assert b.get_session("robot-b", "route").frames == 2
        _denied(lambda: a.get_session("robot-b", "route"))
        _denied(lambda: b.get_session("robot-a", "route"))


def test_restored_sessions_keep_their_owner(trained, tmp_path):
    import shutil

    data_dir, frames = trained
    local = tmp_path / "data"
    shutil.copytree(data_dir, local)
    settings = Settings(data_dir=local, session_ttl_s=120)
    with RunningServer(settings) as srv:
        owner_key, other_key = srv.create_key("robot"), srv.create_key("robot")
        with LocalizationClient(srv.grpc_target, owner_key) as c, c.session("robot-p", "route", reset=True) as s:
            for f in frames[:3]:
                s.localize(f)
    with RunningServer(settings) as srv:  # a clean stop saved the session; this server restores it
        with LocalizationClient(srv.grpc_target, other_key) as intruder:
            _denied(lambda: intruder.session("robot-p", "route", resume=True))
            _denied(lambda: intruder.session("robot-p", "route", reset=True))
        with LocalizationClient(srv.grpc_target, owner_key) as c, c.session("robot-p", "route", resume=True) as s:
            assert s.info["resumed"] and s.info["frames"] == 3
