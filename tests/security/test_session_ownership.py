"""A session belongs to (API key, robot id): a real server, real keys, the real client.

A robot id names a robot within the key that speaks for it (issue 22, case 3: robot-id squatting).
Another key naming the same robot id gets a session of its own: it cannot resume, reset, read or
block the owner's, whichever opened first and however long it renews; the owner's session is
untouched. GetSession/ResetSession of a robot id the key has no session of is NOT_FOUND. Admin keys
read and reset any key's session of a robot id when they have none of their own. A session
restored after a restart keeps its owner, and GetSession finds it before its robot reconnects.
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


def _not_found(call) -> grpc.RpcError:
    with pytest.raises(grpc.RpcError) as info:
        call()
    err = info.value
    assert err.code() == grpc.StatusCode.NOT_FOUND, (err.code(), err.details())
    assert "\n" not in err.details()
    return err


def test_a_squatter_cannot_take_a_robot_id_from_its_owner(server, trained):
    """Key B opens robot fleet-7 first and keeps streaming (renewing): key A, the robot's real owner,
    still opens, streams and reads fleet-7, and neither sees the other's frames."""
    _, frames = trained
    with _client(server, "other") as squatter, _client(server, "owner") as owner:
        with squatter.session("fleet-7", "route", reset=True) as b:
            assert "error" not in b.localize(frames[0])
            with owner.session("fleet-7", "route") as a:  # opened while B's stream is open
                assert not a.info["resumed"] and a.info["session_id"] != b.info["session_id"]
                for f in frames[:3]:
                    assert "error" not in a.localize(f)
                assert "error" not in b.localize(frames[1])  # B's stream goes on too
            assert owner.get_session("fleet-7", "route").frames == 3
            assert squatter.get_session("fleet-7", "route").frames == 2
        # B reopening (resuming) its own session changes nothing of A's
        with squatter.session("fleet-7", "route", resume=True) as b:
            assert b.info["resumed"] and b.info["frames"] == 2
        with owner.session("fleet-7", "route", resume=True) as a:
            assert a.info["resumed"] and a.info["frames"] == 3


def test_another_key_cannot_resume_reset_or_read_a_robots_session(server, trained):
    _, frames = trained
    with _client(server, "owner") as owner:
        with owner.session("robot-7", "route", reset=True) as s:
            for f in frames[:4]:
                assert "error" not in s.localize(f)
            sid = s.info["session_id"]
        for name in ("other", "operator"):
            with _client(server, name) as intruder:
                _not_found(lambda: intruder.get_session("robot-7", "route"))
                _not_found(lambda: intruder.reset_session("robot-7", "route"))
                with intruder.session("robot-7", "route", resume=True) as t:  # its own session, not the owner's
                    assert not t.info["resumed"] and t.info["session_id"] != sid and t.info["frames"] == 0
                with intruder.session("robot-7", "route", reset=True) as t:
                    assert t.info["session_id"] != sid
                assert "error" not in intruder.localize_once("robot-7", "route", frames[0])
        # nothing of the owner's session changed
        info = owner.get_session("robot-7", "route")
        assert info.session_id == sid and info.frames == 4
        with owner.session("robot-7", "route", resume=True) as s:
            assert s.info["resumed"] and s.info["session_id"] == sid and s.info["frames"] == 4
            assert "error" not in s.localize(frames[4])


def test_a_stream_in_progress_cannot_be_taken_over(server, trained):
    """While the owner streams, another key's open of the same robot id (with reset) opens its own
    session and the owner's stream goes on."""
    _, frames = trained
    with _client(server, "owner") as owner, _client(server, "other") as intruder:
        with owner.session("robot-live", "route", reset=True) as s:
            assert "error" not in s.localize(frames[0])
            with intruder.session("robot-live", "route", reset=True) as t:
                assert t.info["session_id"] != s.info["session_id"]
            assert "error" not in s.localize(frames[1])
            assert owner.get_session("robot-live", "route").frames == 2


def test_admin_may_read_and_reset_and_the_owner_keeps_the_session(server, trained):
    _, frames = trained
    with _client(server, "owner") as owner, _client(server, "admin") as admin:
        with owner.session("robot-adm", "route", reset=True) as s:
            for f in frames[:3]:
                s.localize(f)
            sid = s.info["session_id"]
        assert admin.get_session("robot-adm", "route").frames == 3  # it has none of its own: the owner's
        assert admin.reset_session("robot-adm", "route").frames == 0
        with owner.session("robot-adm", "route", resume=True) as s:  # the owner still owns it
            assert s.info["resumed"] and s.info["session_id"] == sid and s.info["frames"] == 0
        with admin.session("robot-adm", "route") as s:  # an admin streaming opens its own
            assert not s.info["resumed"] and s.info["session_id"] != sid
        with _client(server, "other") as intruder:
            _not_found(lambda: intruder.get_session("robot-adm", "route"))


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
        _not_found(lambda: a.get_session("robot-b", "route"))
        _not_found(lambda: b.get_session("robot-a", "route"))


def test_restored_sessions_keep_their_owner_and_get_session_finds_them(trained, tmp_path):
    """After a restart GetSession answers for a restored session before its robot reconnects
    (issue 22, also seen: it was NOT_FOUND until then); another key still gets its own session."""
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
            sid = s.info["session_id"]
    with RunningServer(settings) as srv:  # a clean stop saved the session; this server restores it
        with LocalizationClient(srv.grpc_target, owner_key) as c:
            info = c.get_session("robot-p", "route")  # before the robot reconnects
            assert info.session_id == sid and info.frames == 3 and info.robot_id == "robot-p"
        with LocalizationClient(srv.grpc_target, other_key) as intruder:
            _not_found(lambda: intruder.get_session("robot-p", "route"))
            with intruder.session("robot-p", "route", resume=True) as t:
                assert not t.info["resumed"] and t.info["session_id"] != sid
        with LocalizationClient(srv.grpc_target, owner_key) as c, c.session("robot-p", "route", resume=True) as s:
            assert s.info["resumed"] and s.info["frames"] == 3 and s.info["session_id"] == sid
