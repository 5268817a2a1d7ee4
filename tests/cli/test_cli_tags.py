"""A grown tags map served as a robot uses it: `map create` half the corridor, `map train` with the
DrosoNet tags and SAD, `map extend` by the other half, `serve`, `localize` over gRPC."""
from __future__ import annotations

import shutil

import pytest

from tests.cli.test_cli_e2e import run, served  # noqa: F401  (fixture)


@pytest.mark.realdata
def test_an_extended_tags_map_localizes_over_grpc(corridor_dir, served, tmp_path):  # noqa: F811
    data_dir, target, start = served
    files = sorted((corridor_dir / "reference").iterdir())
    halves = [tmp_path / "first", tmp_path / "second"]
    for folder, part in zip(halves, (files[:60], files[60:]), strict=True):
        folder.mkdir()
        for f in part:
            shutil.copy(f, folder / f.name)
    run("map", "create", "corridor", "--reference", halves[0], "--data-dir", data_dir)
    run("map", "train", "corridor", "--techniques", "droso_tags,sad", "--data-dir", data_dir, "--quiet")
    out = run("map", "extend", "corridor", "--reference", halves[1], "--data-dir", data_dir, "--quiet").stdout
    assert "version 2: ready, 111 places" in out
    key = run("keys", "create", "--scope", "robot", "--data-dir", data_dir).stdout.strip().splitlines()[-1]
    start()
    proc = run("localize", "--map", "corridor", "--query", corridor_dir / "query", "--grpc", target, "--key", key,
               "--ground-truth", corridor_dir / "ground_truth.json", "--quiet")
    r1 = float(proc.stdout.strip().splitlines()[-1].split()[-1])
    print(f"\ncorridor, tags + SAD map grown by `map extend`, default session: R@1 {r1:.3f}")
    assert r1 >= 0.8, proc.stdout
