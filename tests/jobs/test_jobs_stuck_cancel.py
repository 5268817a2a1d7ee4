"""A cancel that the training cannot see: its worker is frozen (SIGSTOP), so it never reaches an epoch
boundary; the executor stops it by force after the grace period. The job ends ``cancelled`` and so
does the version (manifest and database row), not ``failed ... the training process died``.

SQLite only: the backend plays no part here (the cancel path on both backends is
``test_jobs_faults.py::test_cancel_stops_a_training_at_its_next_epoch_even_with_no_grace``).
"""
from __future__ import annotations

import os
import signal

import pytest
from sqlalchemy import select

from service.db.models import Map, MapVersion, MapVersionStatus
from tests.jobs.test_jobs_faults import assert_clean_version, wait_dead, wait_mid_training, worker_pid
from tests.support.api import api_server, client, route, train, upload, wait_job

pytestmark = pytest.mark.timeout(600)


def test_a_frozen_training_cancelled_by_force_leaves_its_version_cancelled(tmp_path, sqlite_url, monkeypatch):
    from tests.support import api as api_support

    monkeypatch.setitem(api_support.TEST_ENV, "VPRLOC_JOBS_CANCEL_GRACE_S", "1")
    with api_server(tmp_path / "data", sqlite_url, monkeypatch) as server:
        http = client(server)
        upload(http, "route", route(20)[0])
        job = train(http, "route", techniques=("region_drosonet",),
                    params={"region_drosonet": {"epochs": 1_000_000, "lr": 1e-2, "batch_size": 16}})
        pid = worker_pid(wait_mid_training(http, job["id"]))
        os.kill(pid, signal.SIGSTOP)  # frozen mid-epoch: it will never see the cancel
        try:
            assert http.post(f"/api/v1/jobs/{job['id']}/cancel").status_code == 202
            done, _ = wait_job(http, job["id"])
        finally:
            try:
                os.kill(pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
        assert done["status"] == "cancelled", done
        assert "grace period" in done["error"], done  # stopped by force, not at an epoch boundary
        wait_dead(pid)
        version = http.get("/api/v1/maps/route/versions/1").json()
        assert version["status"] == "cancelled", version
        assert "grace period" in version["error"], version
        assert_clean_version(server.ctx.data_dir, "route", 1, "cancelled")
        with server.ctx.db() as db:
            row = db.scalars(select(MapVersion).join(Map).where(Map.name == "route")).one()
        assert row.status is MapVersionStatus.CANCELLED, row.status
