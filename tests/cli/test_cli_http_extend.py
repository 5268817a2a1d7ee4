"""``vprloc map extend --http``: the new places uploaded as a version extending the base, trained by a
job with the base's techniques, against a real server over loopback."""
from __future__ import annotations

import pytest

from service.cli import main
from tests.support.api import api_server, route

pytestmark = pytest.mark.timeout(300)


def test_map_extend_over_http(tmp_path, sqlite_url, monkeypatch, capsys):
    ref_files, _, _, _ = route(12)
    first, second = tmp_path / "first", tmp_path / "second"
    for folder, files in ((first, ref_files[:8]), (second, ref_files[8:])):
        folder.mkdir()
        for name, data in files:
            (folder / name).write_bytes(data)
    with api_server(tmp_path / "data", sqlite_url, monkeypatch) as server:
        remote = ["--http", server.http_url, "--key", server.create_key("operator")]
        assert main(["map", "extend", "m", "--reference", str(second), *remote]) == 1  # no map yet: a runtime failure
        assert "m" in capsys.readouterr().err
        assert main(["map", "create", "m", "--reference", str(first), *remote]) == 0
        assert main(["map", "extend", "m", "--reference", str(second), *remote]) == 2  # nothing ready yet
        assert "no ready version to extend" in capsys.readouterr().err
        assert main(["map", "train", "m", "--techniques", "droso_tags,sad", "--wait", "--quiet", *remote]) == 0
        capsys.readouterr()
        assert main(["map", "extend", "m", "--reference", str(second), "--wait", "--quiet", *remote]) == 0
        out = capsys.readouterr().out
        assert "version 2: 12 places (v1 + 4 places)" in out and "succeeded" in out
        # its progress lines read as sentences: no "job 3 queued: -:  (0%)" (issue 26)
        assert main(["map", "extend", "m", "--reference", str(second), "--base-version", "1", "--wait", *remote]) == 0
        err = capsys.readouterr().err
        assert "job 3 " in err and "-:" not in err and ":  (" not in err, err
        assert main(["map", "extend", "m", "--reference", str(second), "--base-version", "5", *remote]) == 2
        assert "v5 is not a ready version" in capsys.readouterr().err
