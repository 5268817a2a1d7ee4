"""The HTTP API (FastAPI), served by the same process as gRPC; OpenAPI at ``/openapi.json``, docs at
``/docs`` (both need a key, as every route but the probes).

Routes (``/api/v1``; every one needs ``authorization: Bearer <key>`` except the two probes):

=========================================================  ==========  ====================================
``GET  /health/live``, ``GET /health/ready``                none        probes
``GET  /health/maps``, ``GET /metrics``                     robot       per-map readiness, Prometheus
``GET  /maps``, ``/maps/{name}``, ``/maps/{name}/versions/{v}``  robot  the store's maps and versions
``POST /maps/{name}/versions`` (``files`` parts / ``archive``)   operator  upload a reference traversal
``DELETE /maps/{name}``, ``/maps/{name}/versions/{v}``      operator    delete (store, registry and rows)
``POST /jobs/train``; ``GET /jobs``, ``/jobs/{id}``          operator    training; status, progress, log
``POST /jobs/{id}/cancel``                                   operator    queued: at once; running: stopped
``POST /evaluations``; ``GET /evaluations``, ``/{id}``       operator    ``query_path`` needs admin
``GET  /evaluations/{id}/plots/{pr|selection}``              operator    PNGs
``GET  /sessions``                                           operator    live robot sessions
=========================================================  ==========  ====================================

Limits (``VPRLOC_UPLOAD_*``, :class:`service.api.uploads.UploadLimits`) and executor settings
(``VPRLOC_JOBS_*``, :class:`service.jobs.ExecutorSettings`) are environment variables.
"""
from .app import create_app

__all__ = ["create_app"]
