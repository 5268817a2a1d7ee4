"""``vprloc map list|show|delete`` and ``vprloc jobs list|show|cancel|delete|logs`` on a data directory
(no server): real models store, real SQLite, real training; every refusal is one line with exit 1."""
from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from service.cli import main
from service.cli.jobs import new_log_lines
from service.config import Settings
from service.db.engine import make_engine, migrate, session_factory
from service.db.models import JobKind
from service.jobs.queue import JobQueue
from tests.support.api import route

from tests.support.cli import run_cli, write_files  # noqa: E402

pytestmark = pytest.mark.timeout(300)
VPRLOC = [sys.executable, "-m", "service.cli"]


_run = run_cli
_write = write_files


@pytest.fixture
def refs(tmp_path) -> Path:
    ref_files, _, _, _ = route(30)
    return _write(tmp_path / "refs", ref_files)


def _one_error_line(err: str, *needles: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vprloc: error: "), err
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


def _assert_throttled(log: list[str], counted: str) -> None:
    """The log's ``k/n`` lines of each stage follow service.progress.Throttle, however long the stage took:
    its first and last line and, between them, a line per 10 % at most once a second (read from the
    ``[  1.6s]`` stamps), so never one per reference."""
    from service.progress import Throttle

    throttle = Throttle()
    stages: dict[str, list[float]] = {}
    for line in log:
        match = re.match(r"\[\s*([0-9.]+)s\] (\S+): .*" + re.escape(counted), line)
        if match:
            stages.setdefault(match[2], []).append(float(match[1]))
    assert stages, log
    for stage, stamps in stages.items():
        assert len(stamps) <= round(1 / throttle.step) + 2, (stage, log)
        between = stamps[1:-1]  # the step lines (the last is the stage's end, printed at once)
        gaps = [b - a for a, b in zip(stamps, between)]
        assert all(gap >= throttle.min_gap_s - 0.1 for gap in gaps), (stage, gaps, log)  # stamps: 0.1 s steps


def test_create_train_list_show_logs_delete(tmp_path, refs, capsys):
    data = ["--data-dir", tmp_path / "data"]
    # a data dir that does not exist (a typo) is named, not created
    code, out, err = _run(capsys, "map", "list", *data)
    assert code == 2 and out == "" and not (tmp_path / "data").exists()
    _one_error_line(err, f"no data directory at {tmp_path / 'data'}", "--data-dir", "vprloc map create")
    (tmp_path / "data").mkdir()
    code, out, _ = _run(capsys, "map", "list", *data)
    assert code == 0 and out.strip() == "no maps yet: vprloc map create NAME --reference DIR"
    assert _run(capsys, "map", "create", "street", "--reference", refs, *data)[0] == 0
    code, out, _ = _run(capsys, "map", "list", *data)
    assert code == 0 and out.splitlines()[0].split() == ["MAP", "VERSIONS", "SERVING", "NEWEST", "PLACES", "TECHNIQUES"]
    assert out.splitlines()[1].split() == ["street", "1", "-", "v1", "created", "30", "-"]
    # a local training is a job with a record and a short log
    code, out, err = _run(capsys, "map", "train", "street", "--techniques", "hog,sad", *data)
    assert code == 0 and out.strip() == "map street version 1: ready (hog, sad); job 1", out
    # throttled: a stage's first and last line and a few between (how many depends on the machine's load),
    # never one per reference
    assert len(err.splitlines()) <= 20 and sum("references" in line for line in err.splitlines()) < 10, err
    code, out, _ = _run(capsys, "jobs", "list", *data)
    assert code == 0 and out.splitlines()[1].split()[:5] == ["1", "train", "succeeded", "street", "v1"]
    code, out, _ = _run(capsys, "jobs", "show", "1", "--json", *data)
    job = json.loads(out)
    assert job["status"] == "succeeded" and job["kind"] == "train" and job["params"]["techniques"] == ["hog", "sad"]
    code, out, _ = _run(capsys, "jobs", "show", "1", *data)
    assert out.startswith("job 1: train map street v1, succeeded, 100%") and "vprloc jobs logs 1" in out
    code, out, _ = _run(capsys, "jobs", "logs", "1", *data)
    log = out.splitlines()
    assert code == 0 and log[-1].endswith("succeeded") and len(log) <= 20, log  # throttled as above, never 1/reference
    _assert_throttled(log, "/30 references")
    code, out, _ = _run(capsys, "map", "show", "street", *data)
    assert out.splitlines()[0] == "map street: 1 version(s), robots localize against v1"
    assert out.splitlines()[2].split()[:3] == ["v1", "ready", "30"] and "hog" in out and "sad" in out
    shown = json.loads(_run(capsys, "map", "show", "street", "--json", *data)[1])
    assert shown["ready_version"] == 1 and set(shown["versions"][0]["techniques"]) == {"hog", "sad"}
    assert json.loads(_run(capsys, "map", "list", "--json", *data)[1])[0] == shown
    # training a ready version again is refused in one line
    code, _, err = _run(capsys, "map", "train", "street", "--techniques", "hog", *data)
    assert code == 2
    _one_error_line(err, "already trained")
    code, out, _ = _run(capsys, "map", "delete", "street", "--version", "1", *data)
    assert code == 0 and out.strip() == "deleted map street v1"
    code, _, err = _run(capsys, "map", "show", "street", *data)
    assert code == 1
    _one_error_line(err, "no map named 'street'")
    code, out, _ = _run(capsys, "jobs", "delete", "1", *data)
    assert code == 0 and out.strip() == "deleted job 1"
    assert _run(capsys, "jobs", "list", *data)[1].strip() == "no jobs"


def test_refusals_are_one_line_with_exit_1(tmp_path, refs, capsys):
    data = ["--data-dir", tmp_path / "data"]
    assert _run(capsys, "map", "create", "street", "--reference", refs, *data)[0] == 0
    url = Settings(data_dir=tmp_path / "data").resolved_database_url
    migrate(url)
    engine = make_engine(url)
    try:
        queued = JobQueue(session_factory(engine)).submit(JobKind.TRAIN, {"map": "street", "version": 1,
                                                                          "techniques": ["hog"]})
    finally:
        engine.dispose()
    for args, needles in [
        (["map", "delete", "street"], ("has queued train job", f"vprloc jobs cancel {queued.id}")),
        (["map", "delete", "street", "--version", "1"], ("has queued train job",)),
        (["map", "train", "street", "--techniques", "hog"], (f"already has training job {queued.id}",)),
        (["jobs", "delete", queued.id], ("is queued; cancel it first",)),
        (["jobs", "show", "99"], ("no job 99",)),
        (["map", "delete", "nosuch"], ("no map named 'nosuch'",)),
        (["map", "delete", "street", "--version", "7"], ("has no version 7",)),
    ]:
        code, _, err = _run(capsys, *args, *data)
        assert code == 1, (args, err)
        _one_error_line(err, *needles)
    code, out, _ = _run(capsys, "jobs", "cancel", queued.id, *data)
    assert code == 0 and out.strip() == f"job {queued.id} cancelled"
    code, _, err = _run(capsys, "jobs", "cancel", queued.id, *data)
    assert code == 1
    _one_error_line(err, "has already cancelled")
    assert _run(capsys, "jobs", "delete", queued.id, *data)[0] == 0
    assert _run(capsys, "map", "delete", "street", *data)[:2] == (0, "deleted map street and all its versions\n")
    # usage errors: exit 2
    code, _, err = _run(capsys, "map", "train", "street", "--params", '{"hog": {"cell": -1}}', *data)
    assert code == 2, err  # checked before a job is recorded
    assert len(err.strip().splitlines()) == 1 and "hog" in err
    with pytest.raises(SystemExit) as exited:
        main(["map", "train", "street", "--params", "[1]"])
    assert exited.value.code == 2
    assert capsys.readouterr().err.strip() == ('vprloc map train: error: argument --params: expected '
                                               '{"technique": {"parameter": value}} (see vprloc map train --help)')
    code, _, err = _run(capsys, "map", "list", "--http", "http://127.0.0.1:9", *data)
    assert code == 2
    _one_error_line(err, "not both")
    with pytest.raises(SystemExit) as exited:
        main(["jobs", "show", "zero"])
    assert exited.value.code == 2


def test_an_unmigrated_database_names_vprloc_migrate(tmp_path, capsys):
    url = f"sqlite:///{tmp_path / 'fresh.db'}"
    for args in (["keys", "create", "--scope", "robot"], ["jobs", "list"], ["keys", "list"]):
        code, _, err = _run(capsys, *args, "--database-url", url)
        assert code == 1, (args, err)
        _one_error_line(err, "run `vprloc migrate`")


def test_a_local_training_is_cancelled_from_another_shell(tmp_path, refs, capsys):
    """`vprloc map train` (no server) heart-beats its job row; `vprloc jobs cancel` stops it between epochs."""
    data = ["--data-dir", str(tmp_path / "data")]
    assert _run(capsys, "map", "create", "street", "--reference", refs, *data)[0] == 0
    env = {**os.environ, "VPRLOC_JOBS_HEARTBEAT_S": "0.2", "VPRLOC_JOBS_PROGRESS_INTERVAL_S": "0"}
    endless = '{"region_drosonet": {"epochs": 100000, "batch_size": 16}}'  # only the cancel ends it
    proc = subprocess.Popen([*VPRLOC, "map", "train", "street", "--techniques", "region_drosonet", "--params", endless,
                             *data],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        for line in proc.stderr:  # wait for the event: the training's first epoch is reported
            if "epoch" in line:
                break
        else:
            raise AssertionError(f"the training ended without an epoch line: {proc.wait()}")
        code, out, _ = _run(capsys, "jobs", "cancel", "1", *data)
        assert code == 0 and "cancel requested" in out
        rest = proc.stderr.read()
        assert proc.wait(timeout=240) == 1
    finally:
        if proc.poll() is None:
            proc.kill()
    _one_error_line(rest.strip().splitlines()[-1], "training job 1 cancelled")
    job = json.loads(_run(capsys, "jobs", "show", "1", "--json", *data)[1])
    assert job["status"] == "cancelled" and "cancelled" in job["log_tail"].splitlines()[-1]
    assert json.loads(_run(capsys, "map", "show", "street", "--json", *data)[1])["versions"][0]["status"] == "cancelled"
    assert "cancelled" in _run(capsys, "map", "show", "street", *data)[1]


def test_a_full_disk_is_one_line_with_exit_1(capsys):
    code, _, err = _run(capsys, "eval", "--synthetic", "30", "--methods", "sad", "--json", "/dev/full", "--quiet")
    assert code == 1
    _one_error_line(err, "No space left on device")


def test_an_unexpected_failure_leaves_its_traceback_in_a_file():
    from service.cli.failures import crash_report as _crash_report

    try:
        {}["missing"]
    except KeyError as exc:
        path = Path(_crash_report(exc))
    text = path.read_text()
    assert "Traceback (most recent call last)" in text and "KeyError: 'missing'" in text
    path.unlink()


def test_new_log_lines_follows_a_rolling_tail():
    assert new_log_lines([], ["a", "b"]) == ["a", "b"]
    assert new_log_lines(["a", "b"], ["a", "b", "c"]) == ["c"]
    assert new_log_lines(["a", "b", "c"], ["c", "d", "e"]) == ["d", "e"]  # the window moved on
    assert new_log_lines(["x"], ["c", "d"]) == ["c", "d"]  # everything seen scrolled out


def test_help_does_not_import_torch():
    probe = ("import sys, contextlib, io\n"
             "from service.cli import main\n"
             "with contextlib.redirect_stdout(io.StringIO()) as out:\n"
             "    try:\n        main(['--help'])\n    except SystemExit:\n        pass\n"
             "    for verb in (['map', '--help'], ['jobs', 'list', '--help']):\n"
             "        try:\n            main(verb)\n        except SystemExit:\n            pass\n"
             "assert 'usage: vprloc' in out.getvalue()\n"
             "print('torch' in sys.modules)\n")
    proc = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, check=False)
    assert proc.returncode == 0 and proc.stdout.strip() == "False", proc.stderr
    started = time.monotonic()  # not asserted: the machine may be busy; shown with -s
    subprocess.run([*VPRLOC, "--help"], capture_output=True, timeout=120, check=True)
    print(f"vprloc --help: {time.monotonic() - started:.2f} s")


def test_a_local_extend_is_a_job(tmp_path, refs, capsys):
    """`vprloc map extend` without a server trains the new version as a job of this process, as `map train`
    does (issue 26: every training is a job)."""
    data = ["--data-dir", tmp_path / "data"]
    assert _run(capsys, "map", "create", "street", "--reference", refs, *data)[0] == 0
    assert _run(capsys, "map", "train", "street", "--techniques", "hog,sad", "--quiet", *data)[0] == 0
    more = _write(tmp_path / "more", route(36)[0][30:])
    code, out, err = _run(capsys, "map", "extend", "street", "--reference", more, "--quiet", *data)
    assert code == 0 and out.startswith("map street version 2: ready, 36 places (") and out.strip().endswith("; job 2")
    code, out, _ = _run(capsys, "jobs", "list", "--json", *data)
    jobs = {j["id"]: j for j in json.loads(out)}
    assert jobs[2]["kind"] == "train" and jobs[2]["status"] == "succeeded" and jobs[2]["version"] == 2, jobs
    assert jobs[2]["params"]["techniques"] == ["hog", "sad"]
    # job ids are never reused: delete job 2, the next training is job 3
    assert _run(capsys, "jobs", "delete", "2", *data)[0] == 0
    again = _write(tmp_path / "again", route(42)[0][36:])
    code, out, err = _run(capsys, "map", "extend", "street", "--reference", again, "--quiet", *data)
    assert code == 0 and out.strip().endswith("; job 3"), (out, err)
