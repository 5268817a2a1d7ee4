"""Recovering running jobs: on this host the processes decide, elsewhere the heartbeat's age.

A job whose executor and worker processes are alive on this host is never taken back for a late
heartbeat (a busy machine delays heartbeats; the executor supervises its worker and the job's
timeout), while a job of another host is, and a job whose worker died here is at once.
"""
from __future__ import annotations

import subprocess
import sys
from datetime import timedelta

import pytest
from sqlalchemy import update

from service.db.models import Job, JobKind, JobStatus, utcnow
from service.jobs.queue import JobQueue, executor_id, worker_id_of


@pytest.fixture
def queue(db_sessions):
    return JobQueue(db_sessions)


@pytest.fixture
def live_child():
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    yield child.pid
    child.kill()
    child.wait()


def _running(queue: JobQueue, db_sessions, worker: str, heartbeat_age_s: float) -> int:
    job = queue.submit(JobKind.TRAIN, {"map": "m", "version": 1})
    claimed = queue.claim(worker)
    assert claimed is not None and claimed.id == job.id
    with db_sessions() as session, session.begin():
        session.execute(update(Job).where(Job.id == job.id)
                        .values(heartbeat_at=utcnow() - timedelta(seconds=heartbeat_age_s)))
    return job.id


def test_a_live_job_on_this_host_is_not_requeued_for_a_late_heartbeat(queue, db_sessions, live_child):
    worker = worker_id_of(executor_id(), live_child)
    job_id = _running(queue, db_sessions, worker, heartbeat_age_s=3600)
    assert queue.recover(stale_s=6, ours={job_id}) == []
    assert queue.get(job_id).status == JobStatus.RUNNING


def test_a_job_of_another_host_is_requeued_once_its_heartbeat_is_stale(queue, db_sessions):
    job_id = _running(queue, db_sessions, "elsewhere.example:4242/4243", heartbeat_age_s=60)
    assert queue.recover(stale_s=600) == []  # not stale yet
    recovered = queue.recover(stale_s=6)
    assert [r.job_id for r in recovered] == [job_id] and "no heartbeat" in recovered[0].reason
    assert queue.get(job_id).status == JobStatus.QUEUED


def test_a_job_whose_worker_died_on_this_host_is_requeued_at_once(queue, db_sessions):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    other_executor = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(600)"])
    try:
        worker = worker_id_of(executor_id(other_executor.pid), dead.pid)
        job_id = _running(queue, db_sessions, worker, heartbeat_age_s=0)
        recovered = queue.recover(stale_s=600)
        assert [r.job_id for r in recovered] == [job_id] and "worker process died" in recovered[0].reason
    finally:
        other_executor.kill()
        other_executor.wait()


def test_take_back_requeues_fences_the_old_worker_and_fails_without_attempts_left(queue):
    """What the executor's reaper does with a dead worker's job (tests/jobs/test_jobs_faults.py kills them
    for real on one backend each; the statements run here on both)."""
    job = queue.submit(JobKind.TRAIN, {"map": "m", "version": 1}, max_attempts=2)
    assert queue.claim("host:1").attempts == 1
    assert queue.reassign(job.id, "host:1", "host:1/2")
    lost = queue.take_back(job.id, "host:1/2", "its worker process exited (-9)")
    assert lost is not None and lost.status == JobStatus.QUEUED and "attempt 1 of 2 lost" in lost.reason
    # the old worker is fenced off: its writes are refused
    assert queue.heartbeat(job.id, "host:1/2") is None
    assert queue.report(job.id, "host:1/2", 0.5, "fit", "epoch 2", "") is None
    assert not queue.finish(job.id, "host:1/2", JobStatus.SUCCEEDED)
    again = queue.claim("host:3")
    assert again is not None and again.id == job.id and again.attempts == 2
    failed = queue.take_back(job.id, "host:3", "its worker process exited (-9)")
    assert failed is not None and failed.status == JobStatus.FAILED and "failed after 2 attempt(s)" in failed.reason
    row = queue.get(job.id)
    assert row.status == JobStatus.FAILED and row.finished_at is not None and row.worker_id is None


def test_a_graceful_take_back_spends_no_attempt(queue):
    """A stopping executor gives its running jobs back (``count_attempt=False``), on both backends."""
    job = queue.submit(JobKind.TRAIN, {"map": "m", "version": 1}, max_attempts=1)
    assert queue.claim("host:1").attempts == 1
    back = queue.take_back(job.id, "host:1", "the executor stopped", count_attempt=False)
    assert back is not None and back.status == JobStatus.QUEUED
    row = queue.get(job.id)
    assert (row.status, row.attempts, row.worker_id, row.stage) == (JobStatus.QUEUED, 0, None, "queued")
    assert queue.claim("host:2").attempts == 1  # its one attempt is still there
