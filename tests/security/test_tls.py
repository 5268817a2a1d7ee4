"""TLS and mutual TLS on both transports, with real certificates made here (trustme): the Python clients,
the dashboard, plaintext refused where TLS is on, bad certificate files and plaintext on an exposed host
refused at start in one line."""
from __future__ import annotations

import functools
import os
import socket
import ssl

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from service.client import LocalizationClient
from service.config import Settings
from service.http_client import ApiClient
from service.startup import StartupError, check_exposure, is_loopback, preflight
from service.tls import TLSConfigError, load_client_tls, load_server_tls
from service.web.auth import COOKIE
from tests.security.support import MAP, Served, free_port, make_certs, make_key, make_map, run_cli_here
from tests.support.server import RunningServer, encode_all

pytestmark = pytest.mark.timeout(300)


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    return make_certs(tmp_path_factory.mktemp("certs"))


def _server(tmp_path_factory, certs, mutual: bool):
    data_dir = tmp_path_factory.mktemp("mtls" if mutual else "tls")
    queries = make_map(data_dir)
    settings = Settings(data_dir=data_dir, tls_cert=certs.cert, tls_key=certs.key,
                        tls_client_ca=certs.client_ca if mutual else None)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("VPRLOC_JOBS_EMBEDDED", "0")
        with RunningServer(settings) as srv:
            srv.https_url = f"https://127.0.0.1:{srv.ctx.http_port}"
            srv.queries = queries
            yield srv


@pytest.fixture(scope="module")
def tls_server(tmp_path_factory, certs):
    yield from _server(tmp_path_factory, certs, mutual=False)


@pytest.fixture(scope="module")
def mtls_server(tmp_path_factory, certs):
    yield from _server(tmp_path_factory, certs, mutual=True)


def localize_three(client: LocalizationClient, queries, robot: str) -> list[dict]:
    with client.session(robot, MAP, reset=True) as session:
        return [session.localize(frame) for frame in queries[:3]]


def assert_answered(answers: list[dict]) -> None:
    assert [a.get("error") for a in answers] == [None, None, None], answers
    assert all(0 <= a["place_index"] < 30 for a in answers)


# ------------------------------------------------------------------------------------ TLS


def test_localize_over_grpc_with_tls(tls_server, certs):
    key = tls_server.create_key("robot")
    with LocalizationClient(tls_server.grpc_target, key, tls_ca=certs.ca) as client:
        assert client.tls
        assert_answered(localize_three(client, tls_server.queries, "tls-robot"))
        once = client.localize_once("tls-robot-2", MAP, tls_server.queries[5])
        assert "error" not in once
    with LocalizationClient(tls_server.grpc_target, key, tls_ca=certs.ca.read_bytes()) as client:  # PEM bytes
        assert "error" not in client.localize_once("tls-robot-3", MAP, tls_server.queries[0])


def test_http_calls_with_tls(tls_server, certs):
    key = tls_server.create_key("operator")
    with ApiClient(tls_server.https_url, key, tls_ca=certs.ca) as api:
        assert api.get_map(MAP)["name"] == MAP
        refs = [(f"r{i}.png", data) for i, data in enumerate(encode_all(tls_server.queries[:12]))]
        created = api.create_map("uploaded-over-tls", refs)
        assert created["n_places"] == 12


def test_a_plaintext_grpc_client_is_refused_where_tls_is_on(tls_server, certs):
    key = tls_server.create_key("robot")
    with LocalizationClient(tls_server.grpc_target, key) as plain:
        with pytest.raises(grpc.RpcError) as caught:
            plain.localize_once("plain-robot", MAP, tls_server.queries[0])
    assert caught.value.code() == grpc.StatusCode.UNAVAILABLE
    with LocalizationClient(tls_server.grpc_target, key, tls_ca=certs.ca) as client:  # TLS still serves
        assert "error" not in client.localize_once("after-plain", MAP, tls_server.queries[0])


def test_plain_http_is_refused_where_tls_is_on(tls_server):
    plain_url = tls_server.https_url.replace("https://", "http://")
    key = tls_server.create_key("operator")
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{plain_url}/api/v1/maps", headers={"authorization": f"Bearer {key}"}, timeout=30)


def test_clients_refuse_a_server_certificate_they_do_not_trust(tls_server, certs, tmp_path):
    key = tls_server.create_key("operator")
    with ApiClient(tls_server.https_url, key) as api:  # the system's roots: trustme's CA is not among them
        with pytest.raises(httpx.ConnectError, match="CERTIFICATE_VERIFY_FAILED"):
            api.get_map(MAP)
    other_ca = make_certs(tmp_path / "other").ca
    with ApiClient(tls_server.https_url, key, tls_ca=other_ca) as api:
        with pytest.raises(httpx.ConnectError, match="CERTIFICATE_VERIFY_FAILED"):
            api.get_map(MAP)
    for client in (LocalizationClient(tls_server.grpc_target, key, tls=True),
                   LocalizationClient(tls_server.grpc_target, key, tls_ca=other_ca)):
        with client, pytest.raises(grpc.RpcError) as caught:
            client.localize_once("untrusting", MAP, tls_server.queries[0])
        assert caught.value.code() == grpc.StatusCode.UNAVAILABLE
        assert "CERTIFICATE_VERIFY_FAILED" in caught.value.details()


def test_the_server_name_is_checked(tls_server, certs):
    """The certificate names 127.0.0.1 and localhost: reached by those it is accepted, by another name
    (the same socket) refused, by the HTTP client's context and by gRPC."""
    key = tls_server.create_key("robot")
    with LocalizationClient(f"localhost:{tls_server.ctx.grpc_port}", key, tls_ca=certs.ca) as client:
        assert "error" not in client.localize_once("by-name", MAP, tls_server.queries[0])
    context = load_client_tls(certs.ca).ssl_context()
    for name, accepted in (("localhost", True), ("robot-depot.example", False)):
        with socket.create_connection(("127.0.0.1", tls_server.ctx.http_port), timeout=30) as raw:
            if accepted:
                context.wrap_socket(raw, server_hostname=name).close()
            else:
                with pytest.raises(ssl.SSLCertVerificationError, match="Hostname mismatch"):
                    context.wrap_socket(raw, server_hostname=name)
    credentials = grpc.ssl_channel_credentials(root_certificates=certs.ca.read_bytes())
    options = [("grpc.ssl_target_name_override", "robot-depot.example")]
    with grpc.secure_channel(tls_server.grpc_target, credentials, options=options) as channel:
        with pytest.raises(grpc.RpcError) as caught:
            health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(), timeout=60)
    assert caught.value.code() == grpc.StatusCode.UNAVAILABLE, caught.value.details()
    print(f"\ngRPC under another name: {caught.value.details()}")


def test_the_dashboard_is_served_over_tls_and_its_secure_cookie_works(tls_server, certs):
    """The dashboard shares the HTTP server, so it is TLS too; its Secure cookie now travels as a browser
    sends it (no test shortcut), and its in-process API client (an ASGI transport) needs no TLS."""
    key = tls_server.create_key("operator")
    verify = ssl.create_default_context(cafile=str(certs.ca))
    with httpx.Client(base_url=tls_server.https_url, verify=verify, timeout=30) as browser:
        signed = browser.post("/ui/signin", data={"key": key, "next": "/ui/maps"})
        assert signed.status_code == 303 and COOKIE in browser.cookies
        page = browser.get("/ui/maps")
        assert page.status_code == 200 and MAP in page.text


# ------------------------------------------------------------------------------------ mutual TLS


def test_mtls_a_client_certificate_from_the_client_ca_works(mtls_server, certs):
    key = mtls_server.create_key("operator")
    with LocalizationClient(mtls_server.grpc_target, key, tls_ca=certs.ca, tls_client_cert=certs.client_cert,
                            tls_client_key=certs.client_key) as client:
        assert_answered(localize_three(client, mtls_server.queries, "mtls-robot"))
    with ApiClient(mtls_server.https_url, key, tls_ca=certs.ca, tls_client_cert=certs.client_cert,
                   tls_client_key=certs.client_key) as api:
        assert api.get_map(MAP)["name"] == MAP


@pytest.mark.parametrize("identity", ["none", "stranger"])
def test_mtls_a_client_without_a_certificate_of_the_client_ca_is_refused(mtls_server, certs, identity):
    key = mtls_server.create_key("operator")
    cert = {"none": {}, "stranger": {"tls_client_cert": certs.stranger_cert, "tls_client_key": certs.stranger_key}}
    with LocalizationClient(mtls_server.grpc_target, key, tls_ca=certs.ca, **cert[identity]) as client:
        with pytest.raises(grpc.RpcError) as caught:
            client.localize_once(f"mtls-{identity}", MAP, mtls_server.queries[0])
        assert caught.value.code() == grpc.StatusCode.UNAVAILABLE
    with ApiClient(mtls_server.https_url, key, tls_ca=certs.ca, **cert[identity]) as api:
        with pytest.raises(httpx.TransportError):
            api.get_map(MAP)
    with LocalizationClient(mtls_server.grpc_target, key, tls_ca=certs.ca, tls_client_cert=certs.client_cert,
                            tls_client_key=certs.client_key) as client:  # the server goes on serving
        assert "error" not in client.localize_once(f"mtls-after-{identity}", MAP, mtls_server.queries[0])  # a robot per key


# ------------------------------------------------------------------------------------ files and policy


def _encrypted_key(certs, path):
    from cryptography.hazmat.primitives import serialization

    key = serialization.load_pem_private_key(certs.key.read_bytes(), password=None)
    path.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                       serialization.BestAvailableEncryption(b"secret")))
    return path


def bad_files(certs, tmp_path):
    """(name, cert, key, client CA, expected message part) for each way the files can be wrong."""
    junk = tmp_path / "junk.pem"
    junk.write_text("this is not a certificate\n")
    corrupt = tmp_path / "corrupt.pem"
    corrupt.write_text("-----BEGIN CERTIFICATE-----\nMIIBnotbase64!!!\n-----END CERTIFICATE-----\n")
    other = make_certs(tmp_path / "other")
    missing = tmp_path / "missing.pem"
    return [
        ("missing cert", missing, certs.key, None, f"TLS certificate {missing} (--tls-cert): file not found"),
        ("cert not PEM", junk, certs.key, None, "(--tls-cert): not a PEM file"),
        ("cert corrupt", corrupt, certs.key, None, "(--tls-cert): not a valid PEM certificate"),
        ("cert is a key", certs.key, certs.key, None, "(--tls-cert): holds no PEM certificate"),
        ("cert is a folder", tmp_path, certs.key, None, "(--tls-cert): is a directory"),
        ("key is a cert", certs.cert, certs.cert, None, "(--tls-key): holds no PEM private key"),
        ("key of another cert", certs.cert, other.key, None, f"does not match the certificate {certs.cert}"),
        ("encrypted key", certs.cert, _encrypted_key(certs, tmp_path / "enc.pem"), None, "passphrase-protected"),
        ("key missing", certs.cert, None, None, "--tls-key (VPRLOC_TLS_KEY) is missing"),
        ("cert missing", None, certs.key, None, "--tls-cert (VPRLOC_TLS_CERT) is missing"),
        ("client CA alone", None, None, certs.client_ca, "--tls-client-ca (VPRLOC_TLS_CLIENT_CA) needs --tls-cert"),
        ("client CA not PEM", certs.cert, certs.key, junk, "(--tls-client-ca): not a PEM file"),
    ]


def test_bad_certificate_files_are_refused_at_start_in_one_line(certs, tmp_path):
    for name, cert, key, client_ca, expected in bad_files(certs, tmp_path):
        with pytest.raises(TLSConfigError) as caught:
            load_server_tls(cert, key, client_ca)
        message = str(caught.value)
        assert expected in message and "\n" not in message, (name, message)
        with pytest.raises(StartupError, match="."):  # and so is the server's start
            preflight(Settings(tls_cert=cert, tls_key=key, tls_client_ca=client_ca, grpc_port=free_port(),
                               http_port=free_port()))
    assert load_server_tls(certs.cert, certs.key, certs.client_ca).mutual


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads any file")
def test_an_unreadable_key_is_refused(certs, tmp_path):
    key = tmp_path / "key.pem"
    key.write_bytes(certs.key.read_bytes())
    key.chmod(0)
    with pytest.raises(TLSConfigError, match=r"\(--tls-key\): not readable"):
        load_server_tls(certs.cert, key, None)


def test_bad_client_tls_material_is_refused(certs, tmp_path):
    other = make_certs(tmp_path / "other")
    with pytest.raises(TLSConfigError, match="--tls-client-key.* is missing"):
        load_client_tls(certs.ca, certs.client_cert, None)
    with pytest.raises(TLSConfigError, match="does not match the client certificate"):
        load_client_tls(certs.ca, certs.client_cert, other.client_key)
    with pytest.raises(TLSConfigError, match=r"TLS CA .* \(--tls-ca\): holds no PEM certificate"):
        load_client_tls(certs.key)
    with pytest.raises(TLSConfigError, match="need an https:// URL"):
        ApiClient("http://127.0.0.1:1", None, tls_ca=certs.ca)
    with pytest.raises(TLSConfigError, match="file not found"):
        LocalizationClient("127.0.0.1:1", None, tls_ca=tmp_path / "nope.pem")


def test_plaintext_on_a_non_loopback_host_needs_insecure(certs):
    for host in ("127.0.0.1", "127.0.0.2", "::1", "localhost"):
        assert is_loopback(host), host
        assert check_exposure(Settings(host=host)) is None
    for host in ("0.0.0.0", "::", "192.0.2.1", "no-such-host.invalid"):
        assert not is_loopback(host), host
        with pytest.raises(StartupError, match=f"refusing to serve {host} without TLS: .*--insecure"):
            check_exposure(Settings(host=host))
        assert check_exposure(Settings(host=host, insecure=True)) is None
        assert check_exposure(Settings(host=host, tls_cert=certs.cert, tls_key=certs.key)) is not None


# ------------------------------------------------------------------------------------ real `vprloc serve`


@pytest.mark.slow
def test_serve_refuses_bad_tls_and_exposed_plaintext_in_one_line(certs, tmp_path):
    junk = tmp_path / "junk.pem"
    junk.write_text("nope")
    other = make_certs(tmp_path / "other")
    cases = [
        (["--tls-cert", junk, "--tls-key", certs.key], {}, f"vprloc: error: TLS certificate {junk} (--tls-cert): "
                                                           "not a PEM file (no '-----BEGIN ...-----' block)"),
        ([], {"VPRLOC_TLS_CERT": str(certs.cert), "VPRLOC_TLS_KEY": str(other.key)},
         f"vprloc: error: TLS key {other.key} (--tls-key): does not match the certificate {certs.cert} (--tls-cert)"),
        (["--host", "0.0.0.0"], {}, "vprloc: error: refusing to serve 0.0.0.0 without TLS: give --tls-cert and "
                                    "--tls-key (VPRLOC_TLS_CERT/VPRLOC_TLS_KEY), or --insecure (VPRLOC_INSECURE=1) "
                                    "to serve plaintext on a network you trust"),
    ]
    for args, env, expected in cases:
        served = Served("--data-dir", tmp_path / "d", "--grpc-port", free_port(), "--http-port", free_port(), *args,
                        env=env)
        rc, seconds = served.wait_exit(120)
        print(f"\n{args or env}: exit {rc} after {seconds:.1f} s")
        assert (rc, served.stderr, served.stdout) == (2, [expected], [])
    assert not (tmp_path / "d").exists()


@pytest.mark.slow
@pytest.mark.parametrize("how", ["flag", "env"])
def test_serve_on_a_non_loopback_host_with_insecure_starts(tmp_path, how):
    args, env = (["--insecure"], {}) if how == "flag" else ([], {"VPRLOC_INSECURE": "1"})
    served = Served("--data-dir", tmp_path / "d", "--host", "0.0.0.0", "--grpc-port", free_port(),
                    "--http-port", free_port(), *args, env={"VPRLOC_JOBS_EMBEDDED": "0", **env})
    try:
        served.wait_ready()
        assert "HTTP http://0.0.0.0:" in served.stdout[-1]
    finally:
        served.stop()


@pytest.fixture(scope="module")
def served_tls(tmp_path_factory, certs):
    """`vprloc serve` over TLS on 0.0.0.0 (no --insecure needed with TLS) and one with mutual TLS."""
    servers = {}
    try:
        for name, extra in (("tls", ["--host", "0.0.0.0"]), ("mtls", ["--tls-client-ca", certs.client_ca])):
            data_dir = tmp_path_factory.mktemp(f"served-{name}")
            queries = make_map(data_dir)
            query_dir = data_dir.parent / f"{name}-queries"
            query_dir.mkdir()
            for i, data in enumerate(encode_all(queries[:6])):
                (query_dir / f"q{i:04d}.png").write_bytes(data)
            grpc_port, http_port = free_port(), free_port()
            served = Served("--data-dir", data_dir, "--grpc-port", grpc_port, "--http-port", http_port,
                            "--tls-cert", certs.cert, "--tls-key", certs.key, *extra, env={"VPRLOC_JOBS_EMBEDDED": "0"})
            servers[name] = served
            served.wait_ready()
            served.grpc = f"127.0.0.1:{grpc_port}"
            served.https = f"https://127.0.0.1:{http_port}"
            served.queries = query_dir
            served.robot = make_key(data_dir, "robot")
            served.operator = make_key(data_dir, "operator")
        yield servers
    finally:
        for served in servers.values():
            served.stop()


@pytest.mark.slow
def test_cli_verbs_with_tls_ca_against_a_real_server(served_tls, certs, capfd, monkeypatch):
    cli = functools.partial(run_cli_here, capfd, monkeypatch)  # in this process: no torch import each
    srv = served_tls["tls"]
    assert "(TLS)" in srv.stdout[-1] and "HTTP https://0.0.0.0:" in srv.stdout[-1]
    ok = cli("localize", "--map", MAP, "--query", srv.queries, "--grpc", srv.grpc, "--key", srv.robot,
             "--tls-ca", certs.ca, "--quiet")
    assert ok.returncode == 0 and ok.stdout.strip().endswith("6/6 frames answered"), ok.stderr
    plain = cli("localize", "--map", MAP, "--query", srv.queries, "--grpc", srv.grpc, "--key", srv.robot, "--quiet")
    assert plain.returncode == 1 and plain.stderr.startswith("vprloc: error: UNAVAILABLE: ")
    assert len(plain.stderr.strip().splitlines()) == 1
    assert "--tls-ca FILE" in plain.stderr, plain.stderr  # the fix, named (issue 26)
    created = cli("map", "create", "cli-tls", "--reference", srv.queries, "--http", srv.https,
                  "--key", srv.operator, env={"VPRLOC_TLS_CA": str(certs.ca)})
    assert created.returncode == 0 and ": 6 places" in created.stdout, created.stderr
    untrusted = cli("map", "create", "cli-tls", "--reference", srv.queries, "--http", srv.https,
                    "--key", srv.operator)
    assert untrusted.returncode == 1 and len(untrusted.stderr.strip().splitlines()) == 1
    assert untrusted.stderr.startswith(f"vprloc: error: cannot talk to the HTTP API {srv.https}: ")
    assert "CERTIFICATE_VERIFY_FAILED" in untrusted.stderr and "--tls-ca FILE" in untrusted.stderr
    # http:// to a TLS server: "Server disconnected without sending a response" no more: use https://
    wrong_scheme = cli("map", "list", "--http", srv.https.replace("https", "http"), "--key", srv.operator)
    assert wrong_scheme.returncode == 1 and len(wrong_scheme.stderr.strip().splitlines()) == 1, wrong_scheme.stderr
    assert f"use {srv.https}" in wrong_scheme.stderr and "--tls-ca" in wrong_scheme.stderr, wrong_scheme.stderr
    over_plain = cli("map", "train", MAP, "--http", srv.https.replace("https", "http"), "--key", srv.operator,
                     "--tls-ca", certs.ca)
    assert over_plain.returncode == 2 and "need an https:// URL" in over_plain.stderr
    evaluated = cli("eval", "--http", srv.https, "--key", srv.operator, "--map", "no-such-map", "--query",
                    srv.queries, "--methods", "hog", "--tls-ca", certs.ca, "--quiet")
    # the TLS handshake worked: the API itself answered (the map does not exist)
    assert evaluated.returncode == 1 and evaluated.stderr.startswith("vprloc: error: HTTP 404"), evaluated.stderr


@pytest.mark.slow
def test_cli_localize_with_a_client_certificate_against_mutual_tls(served_tls, certs, capfd, monkeypatch):
    cli = functools.partial(run_cli_here, capfd, monkeypatch)  # in this process: no torch import each
    srv = served_tls["mtls"]
    assert "(mutual TLS)" in srv.stdout[-1]
    base = ["localize", "--map", MAP, "--query", srv.queries, "--grpc", srv.grpc, "--key", srv.robot,
            "--tls-ca", certs.ca, "--quiet"]
    ok = cli(*base, "--tls-client-cert", certs.client_cert, "--tls-client-key", certs.client_key)
    assert ok.returncode == 0 and ok.stdout.strip().endswith("6/6 frames answered"), ok.stderr
    by_env = cli(*base, env={"VPRLOC_TLS_CLIENT_CERT": str(certs.client_cert),
                             "VPRLOC_TLS_CLIENT_KEY": str(certs.client_key)})
    assert by_env.returncode == 0, by_env.stderr
    refused = cli(*base)
    assert refused.returncode == 1 and refused.stderr.startswith("vprloc: error: UNAVAILABLE: ")
