"""What TLS costs: the same map served by three ``vprloc serve`` processes (plaintext, TLS, mutual TLS),
measured from one client process in interleaved rounds so the shared machine's load falls on all three.

Per mode, medians (and p90) over all rounds of:

- **stream frame**: client round trip of one frame on an open ``Localize`` stream (one in flight), and
  the server's own ``latency_ms`` (which TLS does not touch: the difference is transport);
- **new gRPC channel**: a fresh channel until ready (TCP + HTTP/2 + TLS handshakes);
- **HTTP keep-alive GET** ``/api/v1/health/live`` on an open connection, and **HTTP new connection**
  (a fresh client per GET: TCP + TLS handshakes; every mode's SSL context is built once, outside the
  timing).

Certificates are made by trustme (the test extra); the map is a synthetic route scored by hog and sad
(no training). Ratios are against plaintext in the same run. Usage::

    python benchmarks/tls_overhead.py                 # 5 rounds of 60 frames, 15 handshakes, 60 GETs
    python benchmarks/tls_overhead.py --rounds 2      # quicker

Writes ``benchmarks/results/tls_overhead.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import ssl
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import grpc  # noqa: E402
import httpx  # noqa: E402

from service.client import LocalizationClient  # noqa: E402
from service.tls import load_client_tls  # noqa: E402
from tests.security.support import MAP, Served, free_port, make_certs, make_key, make_map  # noqa: E402
from tests.support.server import encode_all  # noqa: E402
from cpu_record import with_cpu  # noqa: E402

MODES = ("plaintext", "tls", "mtls")


def p(values: list[float], q: float) -> float:
    values = sorted(values)
    return values[min(len(values) - 1, int(q * len(values)))]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--frames", type=int, default=60, help="frames per stream per round")
    parser.add_argument("--handshakes", type=int, default=15, help="new channels / connections per round")
    parser.add_argument("--gets", type=int, default=60, help="keep-alive GETs per round")
    parser.add_argument("--out", default=str(REPO / "benchmarks" / "results" / "tls_overhead.json"))
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="vprloc-tls-bench-"))
    certs = make_certs(work / "certs")
    servers, info = {}, {}
    load_before = os.getloadavg()
    try:
        for mode in MODES:
            data_dir = work / mode
            queries = make_map(data_dir, places=60)
            grpc_port, http_port = free_port(), free_port()
            tls_args = [] if mode == "plaintext" else ["--tls-cert", certs.cert, "--tls-key", certs.key]
            if mode == "mtls":
                tls_args += ["--tls-client-ca", certs.client_ca]
            servers[mode] = Served("--data-dir", data_dir, "--grpc-port", grpc_port, "--http-port", http_port,
                                   *tls_args, env={"VPRLOC_JOBS_EMBEDDED": "0"})
            info[mode] = {"grpc": f"127.0.0.1:{grpc_port}",
                          "http": f"{'http' if mode == 'plaintext' else 'https'}://127.0.0.1:{http_port}",
                          "key": make_key(data_dir, "robot")}
        for served in servers.values():
            served.wait_ready()
        frames = encode_all(queries)
        frame_bytes = statistics.median(len(f) for f in frames)

        def client_kwargs(mode):
            if mode == "plaintext":
                return {}
            kw = {"tls_ca": certs.ca}
            if mode == "mtls":
                kw.update(tls_client_cert=certs.client_cert, tls_client_key=certs.client_key)
            return kw

        unused = ssl.create_default_context()  # built once: httpx would load its CA bundle per client

        def http_verify(mode):
            if mode == "plaintext":
                return unused
            kw = client_kwargs(mode)
            return load_client_tls(kw["tls_ca"], kw.get("tls_client_cert"), kw.get("tls_client_key")).ssl_context()

        samples = {m: {"frame_ms": [], "server_ms": [], "channel_ms": [], "http_keepalive_ms": [],
                       "http_new_ms": []} for m in MODES}
        for r in range(args.rounds):
            order = MODES[r % 3:] + MODES[:r % 3]  # rotate who goes first
            for mode in order:
                s, kw = samples[mode], client_kwargs(mode)
                with LocalizationClient(info[mode]["grpc"], info[mode]["key"], **kw) as client:
                    with client.session(f"bench-{r}", MAP, reset=True) as session:
                        session.localize(frames[0])  # warm (map load on the first round)
                        for i in range(args.frames):
                            t0 = time.perf_counter()
                            answer = session.localize(frames[i % len(frames)])
                            s["frame_ms"].append((time.perf_counter() - t0) * 1e3)
                            s["server_ms"].append(answer["latency_ms"])
                for _ in range(args.handshakes):
                    with LocalizationClient(info[mode]["grpc"], info[mode]["key"], **kw) as client:
                        t0 = time.perf_counter()
                        grpc.channel_ready_future(client.channel).result(timeout=60)
                        s["channel_ms"].append((time.perf_counter() - t0) * 1e3)
                verify = http_verify(mode)
                with httpx.Client(base_url=info[mode]["http"], verify=verify, timeout=60) as http:
                    http.get("/api/v1/health/live").raise_for_status()
                    for _ in range(args.gets):
                        t0 = time.perf_counter()
                        http.get("/api/v1/health/live").raise_for_status()
                        s["http_keepalive_ms"].append((time.perf_counter() - t0) * 1e3)
                for _ in range(args.handshakes):
                    with httpx.Client(base_url=info[mode]["http"], verify=verify, timeout=60) as http:
                        t0 = time.perf_counter()
                        http.get("/api/v1/health/live").raise_for_status()
                        s["http_new_ms"].append((time.perf_counter() - t0) * 1e3)
            print(f"round {r + 1}/{args.rounds} done", file=sys.stderr, flush=True)
    finally:
        for served in servers.values():
            served.stop()

    summary = {m: {k: {"median": statistics.median(v), "p90": p(v, 0.9), "n": len(v)} for k, v in s.items()}
               for m, s in samples.items()}
    rows = [("stream frame round trip", "frame_ms"), ("  server latency_ms", "server_ms"),
            ("new gRPC channel ready", "channel_ms"), ("HTTP GET keep-alive", "http_keepalive_ms"),
            ("HTTP GET new connection", "http_new_ms")]
    print(f"\nmedian ms (p90) over {args.rounds} interleaved rounds; frame {frame_bytes / 1024:.1f} KB PNG; "
          f"load {load_before[0]:.1f} -> {os.getloadavg()[0]:.1f}")
    print(f"{'':28s}" + "".join(f"{m:>22s}" for m in MODES) + f"{'tls/plain':>11s}{'mtls/plain':>11s}")
    for label, key in rows:
        cells = "".join(f"{summary[m][key]['median']:>12.2f} ({summary[m][key]['p90']:7.2f})" for m in MODES)
        base = summary["plaintext"][key]["median"]
        ratios = "".join(f"{summary[m][key]['median'] / base:>11.2f}" for m in ("tls", "mtls"))
        print(f"{label:28s}{cells}{ratios}")
    doc = {"args": vars(args), "frame_bytes_median": frame_bytes, "load_before": load_before,
           "load_after": os.getloadavg(), "machine": platform.platform(), "cpus": os.cpu_count(), "results": summary}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(with_cpu(doc), indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
