"""The operations layer: each use case of the service written once, under every front door.

The HTTP routers (:mod:`service.api.routers`), the dashboard (:mod:`service.web`) and the command
line's local mode call these functions; the command line's ``--http`` mode calls the HTTP API. A
function takes an :class:`OpsContext` (the models store, the database, the defaults and, in a
server, its live sessions and loaded maps), validates its arguments, does the work and returns
domain objects (:class:`~service.store.models_store.VersionInfo`, :class:`~service.db.models.Job`
rows); a refusal is an exception of :mod:`service.ops.errors` (or of the store or
:mod:`service.jobs.manage`), which :data:`service.errors.ERRORS` maps to an HTTP status and a gRPC code.

- :mod:`.maps` — list, read, upload a version, delete a map;
- :mod:`.versions` — read a version and its poses, delete it; the database's copy of the store
  (:func:`.versions.sync`, the only caller of :func:`service.jobs.catalog.sync_version`);
- :mod:`.jobs` — start a training, list, read, cancel, delete jobs; who may change a job;
- :mod:`.evaluations` — the checks of an evaluation's methods, parameters and ground truth, queueing it,
  listing, reading its results, deleting it;
- :mod:`.keys` — API keys; :mod:`.sessions` — live robot sessions.
"""
from __future__ import annotations

from .context import OpsContext

__all__ = ["OpsContext"]
