"""The HTTP API (FastAPI), served by the same process as gRPC; OpenAPI at ``/openapi.json``, docs at
``/docs`` (both need a key, as every route but the probes).

Routes (every one needs ``authorization: Bearer <key>`` except the two probes; the least scope a
key needs; ``tests/api/test_api_routes.py`` checks this table against the app's routes, ``/docs``
describes each one):

    GET     /api/v1/health/live                             none      liveness: the process answers
    GET     /api/v1/health/ready                            none      readiness (503 while loading or draining)
    GET     /api/v1/health/maps                             robot     per-map readiness
    GET     /api/v1/health/info                             robot     the CPU and the kernels chosen for it
    GET     /metrics                                        metrics   Prometheus
    GET     /api/v1/maps                                    robot     the store's maps and versions
    GET     /api/v1/maps/{name}                             robot     one map
    DELETE  /api/v1/maps/{name}                             operator  delete a map (409 while in use)
    POST    /api/v1/maps/{name}/versions                    operator  upload a reference traversal
    GET     /api/v1/maps/{name}/versions/{version}          robot     one version
    GET     /api/v1/maps/{name}/versions/{version}/poses    robot     its places' poses
    DELETE  /api/v1/maps/{name}/versions/{version}          operator  delete a version (409 while in use)
    POST    /api/v1/jobs/train                              operator  start a training
    GET     /api/v1/jobs                                    operator  list jobs
    GET     /api/v1/jobs/{job_id}                           operator  status, progress, log
    POST    /api/v1/jobs/{job_id}/cancel                    operator  queued: at once; running: at its next epoch
    DELETE  /api/v1/jobs/{job_id}                           operator  delete a finished job
    POST    /api/v1/evaluations                             operator  start an evaluation (query_path: admin)
    GET     /api/v1/evaluations                             operator  list evaluations
    GET     /api/v1/evaluations/{job_id}                    operator  an evaluation and its results
    GET     /api/v1/evaluations/{job_id}/plots/{plot}       operator  its PNGs (pr, selection)
    DELETE  /api/v1/evaluations/{job_id}                    operator  delete a finished evaluation
    GET     /api/v1/sessions                                operator  live robot sessions
    GET     /api/v1/keys                                    admin     list API keys
    POST    /api/v1/keys                                    admin     create an API key (shown once)
    POST    /api/v1/keys/{prefix}/revoke                    admin     revoke an API key

Limits (``VPRLOC_UPLOAD_*``, :class:`service.api.uploads.UploadLimits`) and executor settings
(``VPRLOC_JOBS_*``, :class:`service.jobs.ExecutorSettings`) are environment variables.
"""
from .app import create_app

__all__ = ["create_app"]
