"""The tests' own state on the shared Redis and PostgreSQL is settable and never a deployment's (issue 26),
and the shared waits wait for events: slow-but-moving is waited for, gone or silent fails."""
from __future__ import annotations

import subprocess
import sys
import threading
import time

import pytest
from sqlalchemy.engine import make_url

from tests.support import isolation
from tests.support.waits import LineReader, wait_for, wait_ready_line


def test_the_test_redis_is_never_db_0(monkeypatch):
    monkeypatch.delenv(isolation.REDIS_URL_ENV, raising=False)
    assert isolation.test_redis_url() == "redis://127.0.0.1:6379/15"
    monkeypatch.setenv(isolation.REDIS_URL_ENV, "redis://127.0.0.1:6379/6")
    assert isolation.test_redis_url() == "redis://127.0.0.1:6379/6"
    for db0 in ("redis://127.0.0.1:6379/0", "redis://127.0.0.1:6379", "redis://127.0.0.1:6379/"):
        monkeypatch.setenv(isolation.REDIS_URL_ENV, db0)
        with pytest.raises(ValueError, match="database 0.*VPRLOC_TEST_REDIS_URL|VPRLOC_TEST_REDIS_URL.*database 0"):
            isolation.test_redis_url()


def test_the_redis_tests_use_the_setting():
    from tests.serving import test_redis_store, test_replicas

    assert test_redis_store.REDIS_URL == isolation.test_redis_url()
    assert test_replicas.REDIS_URL == isolation.test_redis_url()
    assert isolation.redis_db(test_redis_store.REDIS_URL) != 0


def test_the_database_prefix_is_settable(monkeypatch):
    monkeypatch.setenv(isolation.PREFIX_ENV, "ci_run_7")
    assert isolation.database_name().startswith("ci_run_7_")
    assert isolation.redis_key_prefix().startswith("ci_run_7:")
    monkeypatch.setenv(isolation.PREFIX_ENV, "Bad-Name;")
    with pytest.raises(ValueError, match="VPRLOC_TEST_PREFIX"):
        isolation.database_name()


def test_postgres_databases_are_named_by_the_prefix(postgres_url):
    assert make_url(postgres_url).database.startswith(isolation.test_prefix() + "_")


def test_a_wait_for_a_slow_but_moving_thing_outlasts_its_patience():
    start = time.monotonic()
    ticks = []

    def tick():
        ticks.append(1)
        return len(ticks)

    # 0.3 s of patience, 1 s to wait: progress every poll keeps it waiting
    assert wait_for(lambda: time.monotonic() - start > 1.0, "moving", progress=tick, patience=0.3, interval=0.05)


def test_a_wait_fails_when_nothing_moves_or_the_thing_is_gone():
    with pytest.raises(AssertionError, match="no progress in"):
        wait_for(lambda: False, "stuck", progress=lambda: 1, patience=0.2, interval=0.05)
    with pytest.raises(AssertionError, match="gone"):
        wait_for(lambda: False, "exited", alive=lambda: False)


def test_a_ready_line_is_waited_for_and_an_exit_fails_at_once():
    slow = subprocess.Popen([sys.executable, "-c", "import time; print('warming', flush=True); time.sleep(0.5); "
                             "print('vprloc serving gRPC 127.0.0.1:1', flush=True); time.sleep(0.2)"],
                            stdout=subprocess.PIPE, text=True)
    reader, match = wait_ready_line(slow)
    assert match and "warming" in reader.text()
    slow.wait()
    dead = subprocess.Popen([sys.executable, "-c", "print('boom')"], stdout=subprocess.PIPE, text=True)
    t0 = time.monotonic()
    with pytest.raises(AssertionError, match="did not come up: the output ended"):
        wait_ready_line(dead)
    assert time.monotonic() - t0 < 60  # not the patience: the exit is the event
    dead.wait()


def test_a_line_reader_drains_the_pipe_after_the_match():
    """A server that logs a lot after its ready line never blocks on a full pipe."""
    import os

    read, write = os.pipe()
    reader = LineReader(open(read))

    def log_a_lot():
        with open(write, "w") as out:
            out.write("a\nready\n" + "x\n" * 200_000)  # 400 kB: far past a pipe's 64 kB

    writer = threading.Thread(target=log_a_lot)
    writer.start()
    reader.wait_line("ready", "ready", patience=60)
    writer.join(60)
    assert not writer.is_alive(), "the writer blocked on a full pipe"
