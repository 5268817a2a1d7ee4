"""One error mapping (issue 12 item 2, issue 11 item 6): the table, and both front doors answering from it.

Against a real server: a corrupted model file and a damaged manifest are answered with the right code,
a one-line message without the server's paths, and an error id that finds the details in the log;
over-long names never reach a gRPC header. Unexpected exceptions (a route or a gRPC handler that
raises) get the same treatment.
"""
from __future__ import annotations

import asyncio
import logging
from collections.abc import Iterator

import grpc
import httpx
import pytest

from service import errors
from service.client import LocalizationClient
from service.config import Settings
from service.errors import ERROR_ID_KEY, MAX_MESSAGE, RequestRejected, answer, public_text, rule_for
from service.rpc.errors import ErrorInterceptor
from service.serving.sessions import SessionError, SessionNotFound, TooManySessions
from service.store import ModelsStore
from service.store.models_store import (
    InvalidParameters,
    InvalidUpload,
    MapNotFound,
    StoreError,
    VersionConflict,
    VersionNotFound,
    VersionNotReady,
)
from service.vpr.artifacts import ModelFileError
from tests.security.http_support import hog_map
from tests.support.server import RunningServer

pytestmark = pytest.mark.timeout(300)
Code = grpc.StatusCode


# ------------------------------------------------------------------------------ the table

@pytest.mark.parametrize(("exc", "http", "code", "fault"), [
    (MapNotFound("no map named 'x'"), 404, Code.NOT_FOUND, False),
    (VersionNotFound("map 'x' has no version 3"), 404, Code.NOT_FOUND, False),
    (VersionNotReady("map 'x' v1 is training, not ready"), 409, Code.FAILED_PRECONDITION, False),
    (VersionConflict("map 'x' v1 is ready"), 409, Code.FAILED_PRECONDITION, False),
    (InvalidUpload("bad image"), 400, Code.INVALID_ARGUMENT, False),
    (InvalidParameters("hog: unknown parameter"), 400, Code.INVALID_ARGUMENT, False),
    (SessionNotFound("no live session"), 404, Code.NOT_FOUND, False),
    (TooManySessions("the server holds its maximum"), 503, Code.RESOURCE_EXHAUSTED, False),
    (SessionError("unknown method"), 400, Code.INVALID_ARGUMENT, False),
    (RequestRejected(413, "too big"), 413, Code.RESOURCE_EXHAUSTED, False),
    (RequestRejected(403, "needs admin"), 403, Code.PERMISSION_DENIED, False),
    (StoreError("maps/m/v1/manifest.json: unreadable manifest"), 500, Code.INTERNAL, True),
    (ModelFileError("/srv/x/hog.safetensors: checksum mismatch"), 500, Code.INTERNAL, True),
    (RuntimeError("anything else"), 500, Code.INTERNAL, True),
])
def test_the_table_answers_each_type_the_same_for_both_doors(exc, http, code, fault):
    got = answer(exc, "test")
    assert (got.http, got.grpc, got.error_id is not None) == (http, code, fault)
    assert "\n" not in got.message and len(got.message) <= MAX_MESSAGE


def test_subclasses_follow_their_listed_parent_and_names_mean_nothing():
    class GoneMap(MapNotFound):
        pass

    class MapNotFound_(Exception):  # noqa: N801 - a foreign class that only looks like ours
        pass

    MapNotFound_.__name__ = "MapNotFound"
    assert rule_for(GoneMap("x")).http == 404
    assert rule_for(MapNotFound_("x")) is errors.UNEXPECTED


def test_a_fault_is_logged_with_its_traceback_and_answered_with_an_id_only(caplog):
    try:
        raise RuntimeError("secret at /srv/vprloc/data/db.sqlite: boom")
    except RuntimeError as exc:
        with caplog.at_level(logging.ERROR, logger="vprloc.errors"):
            got = answer(exc, "GET /x")
    assert got.message == f"internal error (error id {got.error_id})"
    assert len(got.error_id) == 12
    record = next(r for r in caplog.records if got.error_id in r.getMessage())
    assert "/srv/vprloc/data/db.sqlite" in record.getMessage() and record.exc_info is not None


@pytest.mark.parametrize(("text", "shown"), [
    ("/tmp/abc/data/maps/m/v1/artifacts/hog.safetensors: checksum mismatch", "hog.safetensors: checksum mismatch"),
    ("cannot read '/home/u/x.png' (denied)", "cannot read 'x.png' (denied)"),
    ("query_path '/etc' is not allowed", "query_path '/etc' is not allowed"),
    ("see https://example.org/a/b and a/b/c", "see https://example.org/a/b and a/b/c"),
    ("two\nlines", "two lines"),
])
def test_public_text_cuts_absolute_paths_and_keeps_one_line(text, shown):
    assert public_text(text) == shown


def test_public_text_is_bounded():
    assert len(public_text("x" * 100_000)) == MAX_MESSAGE


# ------------------------------------------------------------------------------ a real server

@pytest.fixture(scope="module")
def server(tmp_path_factory) -> Iterator[RunningServer]:
    data = tmp_path_factory.mktemp("errors")
    queries = hog_map(data, "route")
    hog_map(data, "broken", techniques=("hog",))
    tensors = data / "maps" / "broken" / "v1" / "artifacts" / "hog.safetensors"
    blob = bytearray(tensors.read_bytes())
    blob[-64:] = bytes(b ^ 0xFF for b in blob[-64:])  # same size, wrong bytes: the checksum fails
    tensors.write_bytes(bytes(blob))
    hog_map(data, "damaged", techniques=("hog",))
    (data / "maps" / "damaged" / "v1" / "manifest.json").write_text("{not json")
    ModelsStore(data).create_version("untrained", [(f"{i}.png", q) for i, q in enumerate(queries[:4])])
    with RunningServer(Settings(data_dir=data, max_sessions=8)) as srv:
        srv.robot = srv.create_key("robot")
        srv.queries = queries
        yield srv


def open_error(server: RunningServer, **open_kw) -> grpc.RpcError:
    with LocalizationClient(server.grpc_target, server.robot) as client:
        with pytest.raises(grpc.RpcError) as info:
            client.session(**open_kw)
    return info.value


def no_server_path(server: RunningServer, text: str) -> bool:
    return str(server.settings.data_dir) not in text and str(server.settings.data_dir.resolve()) not in text


def test_a_corrupted_model_file_is_internal_with_an_error_id_and_no_path(server, caplog):
    with caplog.at_level(logging.ERROR, logger="vprloc.errors"):
        err = open_error(server, robot_id="r1", map_id="broken")
    assert err.code() == Code.INTERNAL
    details = err.details()
    # a fixed message and the id (issue 22, case 5): neither the parser's text nor a path
    assert details.startswith("a model file of the map version failed its checks on the server"), details
    assert "checksum" not in details and "safetensors" not in details and no_server_path(server, details)
    trailer = dict(err.trailing_metadata())
    error_id = trailer[ERROR_ID_KEY]
    assert f"(error id {error_id})" in details
    logged = next(r for r in caplog.records if error_id in r.getMessage())
    assert logged.exc_info is not None  # the traceback is in the log, not in the answer
    with httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {server.robot}"}) as http:
        health = http.get("/api/v1/health/maps").json()["maps"]["broken"]
    assert health["ready"] is False and "checksum mismatch" in health["last_error"]
    assert no_server_path(server, health["last_error"])


def test_a_damaged_manifest_is_500_with_an_error_id_over_http(server, caplog):
    with httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {server.robot}"}) as http:
        with caplog.at_level(logging.ERROR, logger="vprloc.errors"):
            response = http.get("/api/v1/maps/damaged/versions/1")
        listed = http.get("/api/v1/maps/damaged").json()
    assert response.status_code == 500
    body = response.json()
    assert body["error_id"] == response.headers[ERROR_ID_KEY]
    assert body["detail"] == f"a stored map version cannot be read (damaged files on the server) (error id " \
                             f"{body['error_id']})"  # fixed: no parser text (issue 22, case 5)
    assert no_server_path(server, response.text)
    assert any(body["error_id"] in r.getMessage() for r in caplog.records)
    version = listed["versions"][0]  # the listing reports the version as failed, path-free
    assert version["status"] == "failed" and "manifest" in version["error"] and no_server_path(server, version["error"])


def test_both_doors_answer_an_unknown_map_alike(server):
    err = open_error(server, robot_id="r1", map_id="no-such-map")
    with httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {server.robot}"}) as http:
        response = http.get("/api/v1/maps/no-such-map")
    assert err.code() == Code.NOT_FOUND and response.status_code == 404
    assert err.details() == response.json()["detail"] == "no map named 'no-such-map'"
    assert open_error(server, robot_id="r1", map_id="untrained").code() == Code.FAILED_PRECONDITION


@pytest.mark.parametrize(("open_kw", "words"), [
    ({"robot_id": "r1", "map_id": "m" * 10_000}, "map_id is not a map name (10000 characters)"),
    ({"robot_id": "r1", "map_id": "Bad Name"}, "map_id is not a map name"),
    ({"robot_id": "r" * 10_000, "map_id": "route"}, "robot_id is 10000 characters long; at most 128"),
    ({"robot_id": "r1", "map_id": "route", "method": "x" * 100_000}, "method is 100000 characters long"),
    ({"robot_id": "r1", "map_id": "route", "techniques": ["t" * 5000]}, "at most 16 technique names"),
    ({"robot_id": "r1", "map_id": "route", "techniques": ["hog"] * 40}, "at most 16 technique names"),
])
def test_over_long_names_are_invalid_argument_and_never_echoed(server, open_kw, words):
    err = open_error(server, **open_kw)
    assert err.code() == Code.INVALID_ARGUMENT, err
    assert words in err.details() and len(err.details()) <= MAX_MESSAGE


def test_a_status_detail_echoing_a_client_string_stays_bounded(server):
    """GetSession's NOT_FOUND names the robot; a 10k-character robot id is cut, not an 8 KB trailer."""
    with LocalizationClient(server.grpc_target, server.robot) as client:
        with pytest.raises(grpc.RpcError) as info:
            client.get_session("r" * 10_000, "route")
    assert info.value.code() == Code.NOT_FOUND
    assert len(info.value.details()) <= MAX_MESSAGE and info.value.details().endswith("...")


def test_an_unexpected_exception_in_a_route_is_500_with_an_id_and_nothing_else(server, caplog):
    app = server.ctx.http.config.app

    def fault():
        raise RuntimeError("database password is hunter2, file /srv/secret/vprloc.sqlite")

    app.add_api_route("/api/v1/test-only/fault", fault, methods=["GET"])
    with httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {server.robot}"}) as http:
        with caplog.at_level(logging.ERROR, logger="vprloc.errors"):
            response = http.get("/api/v1/test-only/fault")
        assert http.get("/api/v1/maps").status_code == 200  # the connection and the server go on
    body = response.json()
    assert response.status_code == 500
    assert body == {"detail": f"internal error (error id {body['error_id']})", "error_id": body["error_id"]}
    logged = next(r for r in caplog.records if body["error_id"] in r.getMessage())
    assert "hunter2" in logged.getMessage() and logged.exc_info is not None


# ------------------------------------------------------------------------------ the gRPC interceptor alone

def test_the_interceptor_answers_unary_and_streaming_handlers_from_the_table(caplog):
    """A real grpc.aio server with only the interceptor and handlers that raise or abort."""

    async def unary(request, context):
        raise MapNotFound(request.decode())

    async def unary_fault(request, context):
        raise OSError(2, "No such file or directory", "/srv/vprloc/maps/m/v1/places.json")

    async def stream(request, context):
        yield b"one"
        yield b"two"
        raise ValueError("mid-stream failure at /srv/vprloc/tmp/x")

    async def long_abort(request, context):
        await context.abort(Code.INVALID_ARGUMENT, "echo " + "z" * 20_000)

    async def run() -> dict:
        server = grpc.aio.server(interceptors=[ErrorInterceptor()])
        handlers = {
            "Unary": grpc.unary_unary_rpc_method_handler(unary),
            "Fault": grpc.unary_unary_rpc_method_handler(unary_fault),
            "Stream": grpc.unary_stream_rpc_method_handler(stream),
            "Abort": grpc.unary_unary_rpc_method_handler(long_abort),
        }
        server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler("test.Faulty", handlers),))
        port = server.add_insecure_port("127.0.0.1:0")
        await server.start()
        out = {}
        try:
            async with grpc.aio.insecure_channel(f"127.0.0.1:{port}") as channel:
                for name in ("Unary", "Fault", "Abort"):
                    try:
                        await channel.unary_unary(f"/test.Faulty/{name}")(b"no map named 'q'")
                    except grpc.aio.AioRpcError as err:
                        out[name] = (err.code(), err.details(), dict(err.trailing_metadata() or ()))
                call = channel.unary_stream("/test.Faulty/Stream")(b"")
                got = []
                try:
                    async for item in call:
                        got.append(item)
                except grpc.aio.AioRpcError as err:
                    out["Stream"] = (err.code(), err.details(), got)
        finally:
            await server.stop(None)
        return out

    with caplog.at_level(logging.ERROR, logger="vprloc.errors"):
        out = asyncio.run(run())
    assert out["Unary"][:2] == (Code.NOT_FOUND, "no map named 'q'") and ERROR_ID_KEY not in out["Unary"][2]
    code, details, trailer = out["Fault"]
    assert code == Code.INTERNAL and details == f"internal error (error id {trailer[ERROR_ID_KEY]})"
    code, details, got = out["Stream"]
    assert got == [b"one", b"two"] and code == Code.INTERNAL and "error id" in details and "/srv" not in details
    code, details, _ = out["Abort"]
    assert code == Code.INVALID_ARGUMENT and len(details) == MAX_MESSAGE
    assert any("places.json" in r.getMessage() and "/srv/vprloc/maps" in r.getMessage() for r in caplog.records)
