"""A grown tags map served as a robot uses it: `map create` half the corridor, `map train` with the
DrosoNet tags and SAD, `map extend` by the other half, a server, `localize` over gRPC.

The verbs run as ``main(argv)`` in this process and the server in a thread (the same code as
`vprloc serve`; a process each cost a Python + torch import): the command line as real processes,
`serve` included, is tests/cli/test_cli_e2e.py::test_corridor_through_the_cli."""
from __future__ import annotations

import shutil

import pytest

from service.config import Settings
from tests.support.cli import run_cli
from tests.support.server import RunningServer


@pytest.mark.realdata
def test_an_extended_tags_map_localizes_over_grpc(corridor_dir, tmp_path, capsys):
    data_dir = tmp_path / "data"
    files = sorted((corridor_dir / "reference").iterdir())
    halves = [tmp_path / "first", tmp_path / "second"]
    for folder, part in zip(halves, (files[:60], files[60:]), strict=True):
        folder.mkdir()
        for f in part:
            shutil.copy(f, folder / f.name)
    assert run_cli(capsys, "map", "create", "corridor", "--reference", halves[0], "--data-dir", data_dir)[0] == 0
    code, _, err = run_cli(capsys, "map", "train", "corridor", "--techniques", "droso_tags,sad", "--data-dir",
                           data_dir, "--quiet")
    assert code == 0, err
    code, out, err = run_cli(capsys, "map", "extend", "corridor", "--reference", halves[1], "--data-dir", data_dir,
                             "--quiet")
    assert code == 0 and "version 2: ready, 111 places" in out, (out, err)
    code, out, _ = run_cli(capsys, "keys", "create", "--scope", "robot", "--data-dir", data_dir)
    key = out.strip().splitlines()[-1]
    # a frame is never STALE here: the answers must not depend on the shared machine's load
    with RunningServer(Settings(data_dir=data_dir, max_frame_age_ms=0)) as server:
        code, out, err = run_cli(capsys, "localize", "--map", "corridor", "--query", corridor_dir / "query",
                                 "--grpc", server.grpc_target, "--key", key,
                                 "--ground-truth", corridor_dir / "ground_truth.json", "--quiet")
    assert code == 0, err
    r1 = float(out.strip().splitlines()[-1].split()[-1])
    print(f"\ncorridor, tags + SAD map grown by `map extend`, default session: R@1 {r1:.3f}")
    assert r1 >= 0.8, out
