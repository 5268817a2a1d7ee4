"""The command line end to end, as a user runs it: real processes, real files, a real server."""
from __future__ import annotations

import json
import os
import socket
import subprocess
import sys

import pytest

from tests.support.cli import run_cli
from tests.support.waits import wait_ready_line

VPRLOC = [sys.executable, "-m", "service.cli"]


def run(*args, check=True, timeout=600, env=None) -> subprocess.CompletedProcess:
    proc = subprocess.run([*VPRLOC, *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})})
    if check and proc.returncode != 0:
        raise AssertionError(f"vprloc {' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stderr}")
    return proc


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def served(tmp_path):
    """`vprloc serve` on free ports over a data dir; yields (data_dir, grpc_target, process)."""
    data_dir = tmp_path / "data"
    grpc_port, http_port = free_port(), free_port()
    procs = []

    def start():
        proc = subprocess.Popen([*VPRLOC, "serve", "--data-dir", str(data_dir), "--grpc-port", str(grpc_port),
                                 "--http-port", str(http_port)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True)
        procs.append(proc)
        # the event: its ready line (or its exit); its output is read on to the end so the pipe never fills
        wait_ready_line(proc)
        return proc

    yield data_dir, f"127.0.0.1:{grpc_port}", start
    for proc in procs:
        proc.terminate()
        proc.wait(timeout=30)


@pytest.mark.realdata
def test_corridor_through_the_cli(corridor_dir, served, tmp_path, capsys):
    """map create -> map train -> serve -> localize over gRPC, each a real `vprloc` process: R@1 >= 0.9 with
    the default session, and the same per-frame answers as `vprloc eval` gives for that method (the eval,
    the reference figures, runs as ``main(argv)`` in this process: one Python + torch import less)."""
    data_dir, target, start = served
    run("map", "create", "corridor", "--reference", corridor_dir / "reference", "--data-dir", data_dir)
    run("map", "train", "corridor", "--data-dir", data_dir, "--quiet")
    key = run("keys", "create", "--scope", "robot", "--data-dir", data_dir).stdout.strip().splitlines()[-1]
    start()
    out = tmp_path / "answers.json"
    proc = run("localize", "--map", "corridor", "--query", corridor_dir / "query", "--json", out,
               "--grpc", target, "--key", key, "--ground-truth", corridor_dir / "ground_truth.json", "--quiet")
    r1 = float(proc.stdout.strip().splitlines()[-1].split()[-1])
    print(f"\ncorridor through the CLI, default session: R@1 {r1:.3f}")
    assert r1 >= 0.9, proc.stdout
    frames = json.loads(out.read_text())["frames"]
    assert len(frames) == 111 and set(frames[0]) >= {"seq", "place_index", "place_name", "confidence", "technique",
                                                      "active", "reselected", "reliable", "latency_ms"}
    # the same method through `vprloc eval`
    ev = tmp_path / "eval.json"
    method = "a_music(region_drosonet,hog,sad)"  # what a session runs: the defaults
    code, _, err = run_cli(capsys, "eval", "--reference", corridor_dir / "reference", "--query", corridor_dir / "query",
                           "--ground-truth", corridor_dir / "ground_truth.json", "--methods", method, "--json", ev,
                           "--quiet")
    assert code == 0, err
    evaluated = json.loads(ev.read_text())["methods"][method]["per_query"]["match"]
    served_matches = [f["place_index"] for f in frames]
    agree = sum(a == b for a, b in zip(evaluated, served_matches))
    assert agree == len(frames), f"{agree}/{len(frames)} frames agree"


def test_eval_bad_arguments_give_one_line_errors(tmp_path, capsys):
    """Each bad argument ends `vprloc eval` with exit status 2 and one last stderr line ``vprloc: error: ...``
    naming it. The cases run ``main(argv)`` in this process (the argument and error handling under test is
    that code; a process each cost a Python + torch import); the first also runs as a real ``vprloc``
    process, which holds the contract for the exit status and stderr of the command itself."""
    (tmp_path / "ref").mkdir()
    cases = [
        (["eval", "--reference", tmp_path / "missing", "--query", tmp_path / "ref", "--tolerance", 1,
          "--methods", "hog"], "missing"),
        (["eval", "--reference", tmp_path / "ref", "--query", tmp_path / "ref", "--tolerance", 1,
          "--methods", "hog"], "ref"),
        (["eval", "--synthetic", 30, "--methods", "nosuchmethod(hog)"], "nosuchmethod"),
        (["eval", "--synthetic", 30, "--methods", "music(hog"], "unbalanced"),
        (["eval", "--precomputed", tmp_path / "ref", "--ground-truth", tmp_path / "gt.json", "--methods", "HOG"],
         "no <Technique>.npy"),
    ]
    for args, needle in cases:
        code, _, err = run_cli(capsys, *args)
        assert code == 2, (args, err)
        last = err.strip().splitlines()[-1]
        assert last.startswith("vprloc: error:") and needle in last, last
    args, needle = cases[0]
    proc = run(*args, check=False)
    assert proc.returncode == 2, (args, proc.stderr)
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("vprloc: error:") and needle in last, last


def test_eval_names_an_unreadable_image(tmp_path, capsys):
    """In this process (``main(argv)``): the exit status and the line are the command's, see above."""
    import cv2
    import numpy as np

    for name in ("ref", "qry"):
        (tmp_path / name).mkdir()
        for i in range(3):
            cv2.imwrite(str(tmp_path / name / f"{i:03d}.png"), np.full((32, 64), 40 * i, np.uint8))
    (tmp_path / "qry" / "001.png").write_bytes(b"\x89PNG\r\n\x1a\n broken")
    code, _, err = run_cli(capsys, "eval", "--reference", tmp_path / "ref", "--query", tmp_path / "qry",
                           "--tolerance", 0, "--methods", "sad")
    assert code == 2 and "001.png" in err.strip().splitlines()[-1]


@pytest.mark.realdata
def test_eval_precomputed_corridor_json(corridor_dir, tmp_path):
    out = tmp_path / "r.json"
    run("eval", "--precomputed", corridor_dir / "precomputed", "--ground-truth", corridor_dir / "ground_truth.json",
        "--methods", "HOG,NetVLAD,sic(HOG)", "--json", out, "--plot", tmp_path / "pr.png", "--quiet")
    doc = json.loads(out.read_text())["methods"]
    assert round(doc["HOG"]["auc_vprbench"], 3) == 0.697 and round(doc["NetVLAD"]["ep"], 3) == 0.553
    for key in ("auc_vprbench", "auc", "pmr", "r_at_100p", "ep", "recall_at_1", "recall_at_5", "recall_at_10",
                "ms_per_query", "fit_seconds", "model_bytes"):
        assert key in doc["sic(HOG)"]
    assert doc["sic(HOG)"]["recall_at_1"] > doc["HOG"]["recall_at_1"]
    assert (tmp_path / "pr.png").stat().st_size > 10_000


def test_demo_once(tmp_path, capsys):
    """`vprloc demo --once` as ``main(argv)`` in this process (its server, training and robot are the same;
    the command as a real process is test_corridor_through_the_cli's)."""
    code, out, err = run_cli(capsys, "demo", "--once", "--places", 40, "--data-dir", tmp_path / "d", "--grpc-port",
                             free_port(), "--http-port", free_port(), "--quiet")
    assert code == 0, err
    line = [text for text in out.splitlines() if "R@1" in text][-1]
    assert float(line.split("=")[-1]) >= 0.8, out
