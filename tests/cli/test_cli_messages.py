"""Each cryptic message of issue 26 is one line naming the fix: an unmigrated database (`vprloc migrate`), a
value starting with '-' (`--`), an unknown flag of a verb (that verb's --help), a job's stage ("done", not
"done: done"; a queued job without "-:  (0%)"). The data-dir typo is in test_cli_manage.py, the TLS ones in
tests/security/test_tls.py."""
from __future__ import annotations

import pytest

from service.http_client import job_line, stage_text
from tests.cli.test_cli_manage import _one_error_line
from tests.support.api import route
from tests.support.cli import run_cli, write_files


def _usage_line(err: str, *needles: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def test_an_unmigrated_database_names_vprloc_migrate(tmp_path, capsys):
    data = tmp_path / "data"
    refs = write_files(tmp_path / "refs", route(12)[0])
    url = f"sqlite:///{tmp_path / 'empty.sqlite'}"
    data.mkdir()
    for verb in (["map", "list"], ["map", "show", "street"], ["map", "create", "street", "--reference", refs],
                 ["jobs", "list"]):
        code, out, err = run_cli(capsys, *verb, "--data-dir", data, "--database-url", url)
        assert code == 1 and out == "", (verb, out, err)
        _one_error_line(err, "no vprloc tables", "run `vprloc migrate` with the same --database-url")
    assert not (data / "maps").exists() or not any((data / "maps").iterdir())  # nothing created
    assert run_cli(capsys, "migrate", "--data-dir", data, "--database-url", url)[0] == 0
    assert run_cli(capsys, "map", "list", "--data-dir", data, "--database-url", url)[0] == 0


def test_a_value_starting_with_a_dash_names_the_double_dash(tmp_path):
    from service.cli import main

    with pytest.raises(SystemExit) as exited:
        main(["keys", "revoke", "-QsxKvsT", "--data-dir", str(tmp_path)])
    assert exited.value.code == 2


def test_the_dash_hint_is_one_line(tmp_path, capsys):
    from service.cli import main

    with pytest.raises(SystemExit):
        main(["keys", "revoke", "-QsxKvsT", "--data-dir", str(tmp_path)])
    line = _usage_line(capsys.readouterr().err, "PREFIX", "'-QsxKvsT' starts with '-'", "-- -QsxKvsT",
                       "(see vprloc keys revoke --help)")
    assert line.startswith("vprloc keys revoke: error: ")


def test_an_unknown_flag_points_to_its_verbs_help(capsys):
    from service.cli import main

    for argv, prog in ((["serve", "--max-sesions", "3"], "vprloc serve"), (["map", "list", "--bogus"], "vprloc map list")):
        with pytest.raises(SystemExit) as exited:
            main(argv)
        assert exited.value.code == 2
        _usage_line(capsys.readouterr().err, f"{prog}: error: unrecognized arguments: {argv[-2] if argv[0] == 'serve' else argv[-1]}",
                    f"(see {prog} --help)")


def test_a_jobs_stage_reads_as_one_phrase():
    assert stage_text("done", "done") == "done"
    assert stage_text("fit:hog", "3/30 references") == "fit:hog: 3/30 references"
    assert stage_text(None, None) == "" and stage_text("-", "") == ""
    queued = {"id": 3, "status": "queued", "stage": None, "message": None, "progress": 0.0}
    assert job_line(queued) == "job 3 queued"
    running = {"id": 3, "status": "running", "stage": "fit:hog", "message": "12/30 references", "progress": 0.4}
    assert job_line(running) == "job 3 running 40%: fit:hog: 12/30 references"


def test_jobs_show_prints_no_done_done(tmp_path, capsys):
    refs = write_files(tmp_path / "refs", route(12)[0])
    data = ["--data-dir", tmp_path / "data"]
    assert run_cli(capsys, "map", "create", "street", "--reference", refs, *data)[0] == 0
    assert run_cli(capsys, "map", "train", "street", "--techniques", "hog", "--quiet", *data)[0] == 0
    code, out, _ = run_cli(capsys, "jobs", "show", "1", *data)
    assert code == 0 and "done: done" not in out, out
    stage = next(line for line in out.splitlines() if line.strip().startswith("stage:"))
    assert stage.split(":", 1)[1].strip() in ("done", "ready: 1 technique(s) trained"), out
