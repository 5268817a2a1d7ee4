"""The operations layer (service.ops) on a real models store and a real database (SQLite and
PostgreSQL): a training run in this process as a job, cancelled at an epoch boundary; the refusals of
the job use cases, each one the exception the error table maps."""
from __future__ import annotations

import pytest
from sqlalchemy import select

from service import errors
from service.auth import KeyStore
from service.db.models import Job, JobKind, JobStatus, Map, MapVersion, MapVersionStatus
from service.jobs import ExecutorSettings
from service.jobs.manage import JobActive, JobNotFound
from service.jobs.queue import JobQueue
from service.ops import OpsContext
from service.ops import jobs as job_ops
from service.ops import maps as map_ops
from service.ops import versions as version_ops
from service.ops.errors import Conflict, Forbidden, NotFound
from service.store import ModelsStore
from service.store.models_store import InvalidParameters, MapNotFound
from tests.support.api import route

FAST = ExecutorSettings(heartbeat_s=0.1, progress_interval_s=0)


@pytest.fixture
def ops(tmp_path, db_sessions) -> OpsContext:
    return OpsContext(store=ModelsStore(tmp_path / "data"), db=db_sessions, data_dir=tmp_path / "data",
                      default_techniques=("hog",))


@pytest.fixture
def street(ops) -> None:
    map_ops.create_version(ops, "street", route(12)[0])


def _row(ops: OpsContext, name: str, version: int) -> MapVersion:
    with ops.db() as db:
        return db.scalars(select(MapVersion).join(Map).where(Map.name == name, MapVersion.version == version)).one()


def test_an_upload_and_a_training_here_keep_the_database_copy_in_step(ops, street):
    assert _row(ops, "street", 1).status is MapVersionStatus.CREATED
    seen = []
    job, info = job_ops.train_here(ops, "street", progress=lambda f, stage, m: seen.append(stage),
                                   started=lambda job, info: seen.append(job.status), settings=FAST)
    assert job.status is JobStatus.SUCCEEDED and job.kind is JobKind.TRAIN and seen[0] is JobStatus.RUNNING
    assert info is not None and info.ready and "fit:hog" in seen
    assert _row(ops, "street", 1).status is MapVersionStatus.READY
    assert map_ops.read(ops, "street").ready_version == 1
    assert [j.id for j in job_ops.list_jobs(ops, map_name="street")] == [job.id]
    assert job_ops.list_jobs(ops, map_name="other") == []


def test_a_training_here_cancelled_at_an_epoch_boundary_leaves_the_version_cancelled(ops, street):
    """A real RegionDrosoNet training (endless epochs): a cancel recorded while it runs stops it at the
    next epoch's progress call; the job says cancelled, the version and its row 'cancelled'."""
    started: list[Job] = []
    epochs: list[str] = []

    def progress(fraction: float, stage: str, message: str) -> None:
        if stage == "fit:region_drosonet" and "epoch" in message:
            epochs.append(message)
            if len(epochs) == 2:  # past the first epoch: a cancel arrives, as from another shell
                assert JobQueue(ops.db).cancel(started[0].id).cancel_requested

    job, info = job_ops.train_here(ops, "street", techniques=["region_drosonet"],
                                   params={"region_drosonet": {"epochs": 1_000_000, "batch_size": 16}},
                                   progress=progress, started=lambda job, _: started.append(job), settings=FAST)
    assert info is None and job.status is JobStatus.CANCELLED and job.error == "cancelled on request"
    assert len(epochs) == 2, epochs  # stopped at the boundary that followed the request
    version = version_ops.read(ops, "street", 1)
    assert version.status == "cancelled" and version.error == "cancel requested" and version.techniques == {}
    assert not (version.path / "artifacts").exists()
    row = _row(ops, "street", 1)
    assert row.status is MapVersionStatus.CANCELLED and row.error == "cancel requested"
    # a cancelled version may be trained again
    again, trained = job_ops.train_here(ops, "street", settings=FAST)
    assert again.status is JobStatus.SUCCEEDED and trained is not None and trained.ready


def test_the_job_use_cases_refuse_with_what_the_error_table_maps(ops, street):
    keys = KeyStore(ops.db)
    mine = keys.verify(keys.create("operator", "mine")[0])
    theirs = keys.verify(keys.create("operator", "theirs")[0])
    admin = keys.verify(keys.create("admin", "admin")[0])
    refusals = []

    def refused(exc_type, call, *args, **kwargs):
        with pytest.raises(exc_type) as caught:
            call(*args, **kwargs)
        rule = errors.rule_for(caught.value)
        refusals.append((rule.http, str(caught.value)))
        return str(caught.value)

    assert "unknown technique" in refused(InvalidParameters, job_ops.start_training, ops, "street", techniques=["nope"])
    assert "no map" in refused(MapNotFound, job_ops.start_training, ops, "nosuch")
    job = job_ops.start_training(ops, "street", principal=mine)
    assert job.status is JobStatus.QUEUED and job.params[job_ops.CREATOR_PARAM]["key_id"] == mine.key_id
    assert f"already has training job {job.id}" in refused(Conflict, job_ops.start_training, ops, "street")
    assert "only that key or an admin key may cancel" in refused(Forbidden, job_ops.cancel, ops, job.id, theirs)
    assert "cancel it first" in refused(JobActive, job_ops.delete, ops, job.id, mine)
    assert job_ops.cancel(ops, job.id, mine).status is JobStatus.CANCELLED
    assert "has already cancelled" in refused(Conflict, job_ops.cancel, ops, job.id, admin)
    assert refused(JobNotFound, job_ops.get, ops, 999) == "no job 999"
    assert refused(JobNotFound, job_ops.get, ops, job.id, JobKind.EVALUATE) == f"no evaluate job {job.id}"
    assert "no poses" in refused(NotFound, version_ops.poses, ops, "street", 1)
    assert job_ops.delete(ops, job.id, admin).id == job.id
    assert [status for status, _ in refusals] == [400, 404, 409, 403, 409, 409, 404, 404, 404]
