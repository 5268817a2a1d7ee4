"""Issue 11, items 2-4 and 9, tried as an attacker would against a real server: what it answers.

Runs against the checkout given with ``--repo`` (default: this one), using only what every version
of the service has (RunningServer, LocalizationClient, KeyStore, ``vprloc serve``), so the same
command shows the behaviour before and after a change:

    python scripts/security_probe_sessions.py                       # this checkout
    python scripts/security_probe_sessions.py --repo /tmp/base-run  # another one (e.g. main)

Each case prints one line: what was sent and what came back. Default settings throughout (cap 256
sessions, and on a version that has them: 16 streams per key, 30 s idle, 5 s key cache, 5 s
checkpoints), except the race case (cap 8). Takes about three minutes.
"""
from __future__ import annotations

import argparse
import os
import queue
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repo", type=Path, default=Path(__file__).resolve().parents[1])
    parser.add_argument("--only", nargs="*", help="run only these cases (hijack flood race idle revoke kill9 cli)")
    args = parser.parse_args()
    sys.path.insert(0, str(args.repo))
    os.chdir(args.repo)
    import grpc

    from service.client import LocalizationClient
    from service.config import Settings
    from tests.support.server import RunningServer, encode_all

    from service.store import ModelsStore
    from service.vpr.datasets import synthetic_route

    only = set(args.only or ["hijack", "flood", "race", "idle", "revoke", "kill9", "cli"])
    tmp = Path(tempfile.mkdtemp(prefix="probe-"))
    data_dir = tmp / "data"
    refs, queries = synthetic_route(30, seed=0)
    store = ModelsStore(data_dir)
    info = store.create_version("route", [(f"p{i:04d}.png", b) for i, b in enumerate(encode_all(refs))])
    store.train_version("route", info.version, techniques=("hog", "sad"))
    frames = encode_all(queries, ".jpg")

    def say(case: str, sent: str, answer: str) -> None:
        print(f"| {case} | {sent} | {answer} |", flush=True)

    def outcome(fn) -> str:
        try:
            value = fn()
        except grpc.RpcError as err:
            return f"{err.code().name}: {err.details()}"
        return value

    def open_(client, robot, **kw):
        try:
            return client.session(robot, "route", **kw)
        except grpc.RpcError as err:
            return err

    print(f"probing {args.repo}", flush=True)
    print("| case | sent | answer |\n|---|---|---|")
    if "hijack" in only:
        with RunningServer(Settings(data_dir=data_dir)) as srv:
            ka, kb = srv.create_key("robot"), srv.create_key("robot")
            with LocalizationClient(srv.grpc_target, ka) as a, LocalizationClient(srv.grpc_target, kb) as b:
                with a.session("robot-x", "route", reset=True) as s:
                    for f in frames[:3]:
                        s.localize(f)

                def resume():
                    with b.session("robot-x", "route") as s:
                        return f"OK resumed={s.info['resumed']} frames={s.info['frames']}"

                def wipe():
                    with b.session("robot-x", "route", reset=True) as s:
                        return f"OK resumed={s.info['resumed']} frames={s.info['frames']} (owner's sequence wiped)"

                say("hijack: resume", "key B opens robot-x (key A's, 3 frames)", outcome(resume))
                say("hijack: GetSession", "key B GetSession(robot-x)",
                    outcome(lambda: f"OK frames={b.get_session('robot-x', 'route').frames}"))
                say("hijack: LocalizeOnce", "key B LocalizeOnce(robot-x)",
                    outcome(lambda: f"OK place {b.localize_once('robot-x', 'route', frames[0]).get('place_index')}"))
                say("hijack: ResetSession", "key B ResetSession(robot-x)",
                    outcome(lambda: f"OK frames={b.reset_session('robot-x', 'route').frames} (wiped)"))
                say("hijack: reset=true", "key B opens robot-x with reset=true", outcome(wipe))
                say("owner afterwards", "key A GetSession(robot-x)",
                    outcome(lambda: f"OK frames={a.get_session('robot-x', 'route').frames}"))
    if "flood" in only:
        with RunningServer(Settings(data_dir=data_dir)) as srv:
            kf, kg = srv.create_key("robot"), srv.create_key("robot")
            with LocalizationClient(srv.grpc_target, kf) as f_, LocalizationClient(srv.grpc_target, kg) as g:
                with g.session("g-parked", "route", reset=True) as s:
                    s.localize(frames[0])
                results = [None] * 270
                def one(i):
                    results[i] = open_(f_, f"flood-{i}")
                threads = [threading.Thread(target=one, args=(i,)) for i in range(270)]
                for t in threads:
                    t.start()
                for t in threads:
                    t.join()
                held = [r for r in results if not isinstance(r, grpc.RpcError)]
                refused = [r for r in results if isinstance(r, grpc.RpcError)]
                codes = sorted({e.code().name for e in refused})
                say("flood: 270 silent streams, key F", "270 OpenSession then nothing",
                    f"{len(held)} held open, {len(refused)} refused {codes}")
                say("flood: another key's new robot", "key G opens g-new",
                    outcome(lambda: (lambda s: (s.close(), "OK served")[1])(g.session("g-new", "route"))))
                say("flood: another key's parked session", "key G GetSession(g-parked)",
                    outcome(lambda: f"OK frames={g.get_session('g-parked', 'route').frames}"))
                for s in held:
                    s.close()
    if "race" in only:
        with RunningServer(Settings(data_dir=data_dir, max_sessions=8, max_streams_per_key=64)) as srv:
            keys = [srv.create_key("robot"), srv.create_key("robot")]
            clients = [LocalizationClient(srv.grpc_target, k) for k in keys]
            for i in range(8):  # the registry full of parked (idle) sessions: every open must evict
                with clients[i % 2].session(f"parked-{i}", "route") as s:
                    s.localize(frames[0])
            barrier = threading.Barrier(96)
            results = {}
            def race(i):
                barrier.wait()
                results[i] = open_(clients[i % 2], f"race-{i}")
            threads = [threading.Thread(target=race, args=(i,)) for i in range(96)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            held = {i: s for i, s in results.items() if not isinstance(s, grpc.RpcError)}
            live = {s.robot_id for s in srv.ctx.sessions.list()}
            orphans = [i for i in held if f"race-{i}" not in live]
            say("race: 96 concurrent opens, cap 8", "8 parked sessions, then 96 OpenSession at once (2 keys)",
                f"{len(held)} streams held, {len(orphans)} of them on sessions evicted from the registry, "
                f"registry holds {len(live)}")
            for s in held.values():
                s.close()
            for c in clients:
                c.close()
    if "idle" in only:
        with RunningServer(Settings(data_dir=data_dir)) as srv:
            key = srv.create_key("robot")
            with LocalizationClient(srv.grpc_target, key) as c:
                s = c.session("idle", "route")
                box: queue.Queue = queue.Queue()
                threading.Thread(target=lambda: box.put(outcome(lambda: str(s.receive()))), daemon=True).start()
                t0 = time.monotonic()
                try:
                    answer = box.get(timeout=45)
                    say("idle stream", "OpenSession, then nothing for 45 s",
                        f"closed after {time.monotonic() - t0:.1f} s: {answer}")
                except queue.Empty:
                    say("idle stream", "OpenSession, then nothing for 45 s", "still open after 45 s")
    if "revoke" in only:
        with RunningServer(Settings(data_dir=data_dir)) as srv:
            key = srv.create_key("robot")
            with LocalizationClient(srv.grpc_target, key) as c:
                s = c.session("revoked", "route")
                s.localize(frames[0])
                srv.ctx.keys.revoke(key)
                t0 = time.monotonic()
                answer = "still answering after 70 s"
                n = 0
                while time.monotonic() - t0 < 70:
                    try:
                        s.localize(frames[n % len(frames)])
                        n += 1
                        time.sleep(0.2)
                    except grpc.RpcError as err:
                        answer = (f"ended {time.monotonic() - t0:.1f} s after revocation: "
                                  f"{err.code().name}: {err.details()}")
                        break
                say("revoked key's open stream", "frames at 5 Hz after KeyStore.revoke", answer)
    if "kill9" in only:
        ports = []
        for _ in range(2):
            with socket.socket() as sock:
                sock.bind(("127.0.0.1", 0))
                ports.append(sock.getsockname()[1])
        env = {k: v for k, v in os.environ.items() if not k.startswith("VPRLOC_")}
        env["VPRLOC_JOBS_EMBEDDED"] = "0"
        log = tmp / "serve.log"

        def start():
            offset = log.stat().st_size if log.exists() else 0
            proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--data-dir", str(data_dir),
                                     "--grpc-port", str(ports[0]), "--http-port", str(ports[1])],
                                    stdout=open(log, "a"), stderr=subprocess.STDOUT, env=env, cwd=args.repo)
            while "vprloc serving" not in log.read_text()[offset:]:
                time.sleep(0.1)
            return proc

        from service.auth import KeyStore
        from service.db.engine import default_database_url, make_engine, migrate, session_factory

        migrate(default_database_url(data_dir))
        engine = make_engine(default_database_url(data_dir))
        key, _ = KeyStore(session_factory(engine)).create("robot", "kill9")
        engine.dispose()
        proc = start()
        with LocalizationClient(f"127.0.0.1:{ports[0]}", key) as c:
            s = c.session("robot-k", "route", reset=True)
            for f in frames[:20]:
                s.localize(f)
            time.sleep(7)  # more than one checkpoint interval (5 s) with the session unchanged
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        proc = start()
        with LocalizationClient(f"127.0.0.1:{ports[0]}", key) as c:
            with c.session("robot-k", "route") as s:
                answer = f"resumed={s.info['resumed']} frames={s.info['frames']}"
                after = s.localize(frames[20])
                answer += f"; next frame {'answered' if 'error' not in after else after['error']}"
        proc.terminate()
        proc.wait()
        say("kill -9", "20 frames, 7 s pause, SIGKILL, restart, reconnect", answer)
    if "cli" in only:
        for verb in ("list", "revoke"):
            argv = [sys.executable, "-m", "service.cli", "keys", verb] + (["ABCDEFGH"] if verb == "revoke" else []) \
                + ["--data-dir", str(data_dir)]
            proc = subprocess.run(argv, capture_output=True, text=True, cwd=args.repo)
            last = (proc.stderr.strip().splitlines() or proc.stdout.strip().splitlines() or [""])[-1]
            say(f"vprloc keys {verb}", " ".join(["vprloc", "keys", verb] + argv[5:-2]),
                f"exit {proc.returncode}: {last[:120]}")


if __name__ == "__main__":
    main()
