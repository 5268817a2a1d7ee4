"""The ``vprloc`` command line.

``vprloc eval`` trains or builds each method on a reference traversal, scores a query traversal and
prints the field's metrics side by side (see :mod:`service.vpr.evaluation`); ``vprloc map`` and
``vprloc jobs`` manage what was made, on the data directory or through a server's API (``--http``),
with the same text either way and ``--json`` for scripts.

Every failure a user can meet ends with one line ``vprloc: error: ...`` naming what to do: exit
status 2 for a usage error (bad arguments, a missing folder, an unreadable image, an unknown method),
1 for a runtime one (a refusal, an unreachable server or database, a failed job). An unexpected
exception is one line too, naming the file its traceback went to. Heavy imports (torch) wait for the
verbs that compute, so ``vprloc --help`` answers at once.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Sequence

EXIT_USAGE = 2


class CLIError(Exception):
    """A usage error (bad arguments, a missing input file): printed as one line, exit status 2."""


def Reporter(quiet: bool = False):
    """Progress on stderr: a tqdm bar per stage on a terminal, throttled lines elsewhere
    (:class:`service.progress.ProgressPrinter`)."""
    from .progress import ProgressPrinter

    return ProgressPrinter(quiet)


# -- eval ------------------------------------------------------------------------------------------
def _load_precomputed(folder: Path) -> dict:
    import numpy as np

    if not folder.is_dir():
        raise CLIError(f"{folder}: precomputed folder not found")
    matrices = {}
    for path in sorted(folder.glob("*.npy")):
        try:
            arr = np.load(path, allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise CLIError(f"{path}: not a readable numeric .npy file ({exc})") from exc
        if arr.ndim != 2 or not np.issubdtype(arr.dtype, np.number):
            raise CLIError(f"{path}: expected a 2-D numeric matrix (queries x references), got {arr.shape} {arr.dtype}")
        matrices[path.stem] = arr
    if not matrices:
        raise CLIError(f"{folder}: no <Technique>.npy similarity matrices found")
    return matrices


def _ground_truth(args, n_queries: int, n_references: int):
    from .vpr.metrics import GroundTruth

    if args.ground_truth:
        path = Path(args.ground_truth)
        if not path.is_file():
            raise CLIError(f"{path}: ground-truth file not found")
        gt = GroundTruth.from_json(path, n_references=n_references)
    else:
        gt = GroundTruth.from_tolerance(n_queries, n_references, args.tolerance)
    gt.validate(n_queries, n_references)
    return gt


def _print_table(results: dict, out=None) -> None:
    out = out or sys.stdout
    cols = [("method", None), ("R@1", "recall_at_1"), ("R@5", "recall_at_5"), ("R@10", "recall_at_10"),
            ("AUC(VPR-Bench)", "auc_vprbench"), ("AUC(std)", "auc"), ("EP", "ep"), ("R@100P", "r_at_100p"),
            ("ms/query", "ms_per_query"), ("fit s", "fit_seconds"), ("runs", "technique_runs")]
    rows = []
    for name, res in results.items():
        row = [name]
        for _, key in cols[1:]:
            v = res.get(key)
            row.append("-" if v is None else (f"{v:d}" if isinstance(v, int) else f"{v:.3f}"))
        rows.append(row)
    widths = [max(len(c[0]), *(len(r[i]) for r in rows)) for i, c in enumerate(cols)]
    print("  ".join(c[0].ljust(w) for c, w in zip(cols, widths)), file=out)
    for r in rows:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths)), file=out)


def cmd_eval(args) -> int:
    from .vpr import evaluation
    from .vpr.sequence.spec import parse as parse_method
    from .vpr.sequence.spec import split_methods

    try:
        methods = split_methods(args.methods)
        for m in methods:
            parse_method(m)
    except ValueError as exc:
        raise CLIError(f"--methods: {exc}") from exc
    say = Reporter(args.quiet)
    if args.http or args.map:
        return _eval_over_http(args, methods, say)
    if args.precomputed:
        if args.reference or args.query or args.synthetic:
            raise CLIError("--precomputed excludes --reference, --query and --synthetic")
        if not args.ground_truth:
            raise CLIError("--precomputed needs --ground-truth FILE")
        matrices = _load_precomputed(Path(args.precomputed))
        shape = next(iter(matrices.values())).shape
        gt = _ground_truth(args, *shape)
        results = evaluation.run_precomputed(methods, matrices, gt, say)
        dataset = {"precomputed": str(args.precomputed), "n_queries": shape[0], "n_references": shape[1]}
    else:
        references, queries, dataset = _load_traversals(args, say)
        gt = _ground_truth(args, len(queries), len(references))
        results, _ = evaluation.run_live(methods, references, queries, gt, seed=args.seed, progress=say)
    table = {name: res.to_dict(per_query=False) for name, res in results.items()}
    _print_table(table)
    if args.json:
        doc = {"dataset": dataset, "seed": args.seed,
               "methods": {name: res.to_dict(per_query=True) for name, res in results.items()}}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(doc, indent=1))
        say(f"wrote {args.json}")
    if args.plot:
        from .plots import plot_pr_curves

        plot_pr_curves(results, gt, args.plot)
        say(f"wrote {args.plot}")
    if args.plot_selection:
        from .plots import plot_selection

        if not plot_selection(results, args.plot_selection):
            raise CLIError("--plot-selection needs at least one music/a_music method in --methods")
        say(f"wrote {args.plot_selection}")
    return 0


def _eval_over_http(args, methods: list[str], say) -> int:
    """``vprloc eval --http URL --map NAME --query DIR``: an evaluation job on the server."""
    settings = _settings(args)
    if not (settings.http and args.map and args.query):
        raise CLIError("evaluating through the API needs --http URL (or VPRLOC_HTTP), --map NAME and --query DIR")
    if args.reference or args.precomputed or args.synthetic or args.slice:
        raise CLIError("with --http the map is the reference: --reference, --precomputed, --synthetic and --slice "
                       "do not apply")
    ground_truth = None
    if args.ground_truth:
        path = Path(args.ground_truth)
        if not path.is_file():
            raise CLIError(f"{path}: ground-truth file not found")
        ground_truth = json.loads(path.read_text())
    with _api_client(settings) as api:
        if args.query_on_server:
            submitted = api.evaluate(args.map, methods, query_path=str(Path(args.query).resolve()),
                                     version=args.map_version, tolerance=args.tolerance, ground_truth=ground_truth,
                                     seed=args.seed)
        else:
            say(f"uploading the queries in {args.query}")
            submitted = api.evaluate(args.map, methods, _read_upload(args.query), version=args.map_version,
                                     tolerance=args.tolerance, ground_truth=ground_truth, seed=args.seed)
        job = submitted["job"]
        print(f"evaluation job {job['id']} queued for map {job['map']} v{job['version']}: "
              f"{_dashboard_url(settings, job)}", file=sys.stderr)
        job = _follow_job(api, job["id"], say)
        if job["status"] != "succeeded":
            raise RuntimeFailure(f"evaluation job {job['id']} {job['status']}: {job['error']} "
                                 f"(vprloc jobs logs {job['id']})")
        evaluation = api.evaluation(job["id"])
        doc = evaluation["results"]
        _print_table({name: {k: v for k, v in res.items() if k != "per_query"} for name, res in doc["methods"].items()})
        if args.json:
            Path(args.json).parent.mkdir(parents=True, exist_ok=True)
            Path(args.json).write_text(json.dumps(doc, indent=1))
            say(f"wrote {args.json}")
        for flag, plot in ((args.plot, "pr"), (args.plot_selection, "selection")):
            if flag:
                if plot not in evaluation["plots"]:
                    raise CLIError(f"the evaluation has no {plot} plot (selection needs a music/a_music method)")
                api.download(evaluation["plots"][plot], flag)
                say(f"wrote {flag}")
    return 0


def _load_traversals(args, say):
    from .vpr.datasets import read_traversal, synthetic_route

    if args.synthetic:
        if args.reference or args.query:
            raise CLIError("--synthetic excludes --reference and --query")
        say(f"synthetic route: {args.synthetic} places, seed {args.seed}")
        references, queries = synthetic_route(args.synthetic, seed=args.seed)
        return references, queries, {"synthetic": args.synthetic}
    if not (args.reference and args.query):
        raise CLIError("give --reference DIR and --query DIR (or --precomputed DIR, or --synthetic N)")
    say(f"reading {args.reference} and {args.query}")
    _, references = read_traversal(args.reference)  # decoded per technique, as serving decodes frames
    _, queries = read_traversal(args.query)
    dataset = {"reference": str(args.reference), "query": str(args.query)}
    if args.slice:
        start, end = args.slice
        if end > min(len(references), len(queries)):
            raise CLIError(f"--slice {start}:{end} is beyond the traversals "
                           f"({len(references)} references, {len(queries)} queries)")
        references, queries = references[start:end], queries[start:end]
        dataset["slice"] = [start, end]
    dataset.update(n_references=len(references), n_queries=len(queries))
    return references, queries, dataset


# -- service verbs -----------------------------------------------------------------------------
def _settings(args):
    from .config import load_settings

    return load_settings(
        dataset_roots=tuple(getattr(args, "dataset_root", None) or ()) or None,
        data_dir=getattr(args, "data_dir", None), database_url=getattr(args, "database_url", None),
        http_port=getattr(args, "http_port", None), grpc_port=getattr(args, "grpc_port", None),
        host=getattr(args, "host", None), grpc=getattr(args, "grpc", None), http=getattr(args, "http", None),
        api_key=getattr(args, "key", None), process_techniques=getattr(args, "process_techniques", None),
        technique_processes=getattr(args, "technique_processes", None),
        max_frame_age_ms=getattr(args, "max_frame_age_ms", None), max_decodes=getattr(args, "max_decodes", None),
        session_candidates=getattr(args, "session_candidates", None),
        tls_cert=getattr(args, "tls_cert", None), tls_key=getattr(args, "tls_key", None),
        tls_client_ca=getattr(args, "tls_client_ca", None), insecure=getattr(args, "insecure", None),
        tls_ca=getattr(args, "tls_ca", None), tls_client_cert=getattr(args, "tls_client_cert", None),
        tls_client_key=getattr(args, "tls_client_key", None),
        max_streams_per_key=getattr(args, "max_streams_per_key", None),
        stream_idle_s=getattr(args, "stream_idle_s", None), key_cache_s=getattr(args, "key_cache_s", None),
        session_checkpoint_s=getattr(args, "session_checkpoint_s", None),
        session_store=getattr(args, "session_store", None),
        session_store_prefix=getattr(args, "session_store_prefix", None),
        session_lease_ms=getattr(args, "session_lease_ms", None),
        session_write_every=getattr(args, "session_write_every", None),
        max_batch=getattr(args, "max_batch", None), max_batch_delay_us=getattr(args, "max_batch_delay_us", None),
    )


def _grpc_client(settings):
    """A :class:`service.client.LocalizationClient` for ``--grpc``: over TLS when ``--tls-ca`` (or a
    client certificate) is given (a bad TLS file is a one-line error: TLSConfigError is a ValueError)."""
    from .client import LocalizationClient

    return LocalizationClient(settings.grpc, settings.api_key, tls_ca=settings.tls_ca,
                              tls_client_cert=settings.tls_client_cert, tls_client_key=settings.tls_client_key)


def _api_client(settings):
    """A :class:`service.http_client.ApiClient` for ``--http``: an https:// URL is verified against
    ``--tls-ca`` (default: the system's roots); TLS flags with an http:// URL are refused."""
    from .http_client import ApiClient

    return ApiClient(settings.http, settings.api_key, tls_ca=settings.tls_ca,
                     tls_client_cert=settings.tls_client_cert, tls_client_key=settings.tls_client_key)


def _executor_settings(args, **overrides):
    """Executor settings from ``VPRLOC_JOBS_*`` / ``RAY_ADDRESS``, overridden by ``--executor`` and
    ``--ray-address``."""
    from .jobs import ExecutorSettings

    if getattr(args, "executor", None):
        overrides["executor"] = args.executor
    if getattr(args, "ray_address", None):
        overrides["ray_address"] = args.ray_address
    return ExecutorSettings(**overrides)


def cmd_serve(args) -> int:
    import asyncio

    from . import logs
    from .startup import StartupError, preflight

    settings = _settings(args)
    if args.no_auth:
        settings.auth = False
    try:
        preflight(settings)  # a taken port or a bad TLS file: one line, in a moment, before any log line
        from .db.engine import ensure_schema

        Path(settings.data_dir).mkdir(parents=True, exist_ok=True)
        migrated = ensure_schema(settings.resolved_database_url)  # empty or older: to head; newer: one line
        if migrated:
            print(f"vprloc serve: {migrated}", file=sys.stderr, flush=True)
        logs.configure()
        from .app import serve

        asyncio.run(serve(settings, executor_settings=_executor_settings(args)))
    except StartupError as exc:
        raise CLIError(str(exc)) from None
    return 0


def cmd_migrate(args) -> int:
    from .db.engine import migrate

    settings = _settings(args)
    Path(settings.data_dir).mkdir(parents=True, exist_ok=True)
    from sqlalchemy.engine import make_url

    migrate(settings.resolved_database_url)
    print(f"database at head: {make_url(settings.resolved_database_url).render_as_string(hide_password=True)}")
    return 0


def _keys_over_http(args, settings) -> bool:
    """Whether a ``keys`` verb goes through the HTTP API: ``--http`` (or VPRLOC_HTTP without
    ``--data-dir`` / ``--database-url`` on the command line, which name the database directly)."""
    direct = bool(getattr(args, "data_dir", None) or getattr(args, "database_url", None))
    if getattr(args, "http", None) and direct:
        raise CLIError("give either --http URL (through the server's API) or --data-dir/--database-url "
                       "(the database directly), not both")
    if not settings.http or direct:
        return False
    if not settings.api_key:
        raise CLIError("managing keys through the API needs an admin key: --key KEY (or VPRLOC_API_KEY)")
    return True


def _key_store(settings):
    """A KeyStore on the settings' database (the embedded SQLite default migrates itself) and its engine."""
    from .auth import KeyStore
    from .db.engine import make_engine, migrate, session_factory

    Path(settings.data_dir).mkdir(parents=True, exist_ok=True)
    url = settings.resolved_database_url
    if settings.database_url is None:
        migrate(url)
    engine = make_engine(url)
    return KeyStore(session_factory(engine)), engine


def cmd_keys_create(args) -> int:
    settings = _settings(args)
    name = args.name or f"{args.scope} key"
    if _keys_over_http(args, settings):
        with _api_client(settings) as api:
            created = api.create_key(args.scope, name)
        plaintext, prefix = created["key"], created["prefix"]
    else:
        store, engine = _key_store(settings)
        try:
            plaintext, key = store.create(args.scope, name)
        finally:
            engine.dispose()
        prefix = key.prefix
    print(f"created {args.scope} key {prefix}... (shown once; store it now)", file=sys.stderr)
    print(plaintext)
    return 0


def _when(text: str | None) -> str:
    """An ISO time as ``YYYY-MM-DD HH:MM:SSZ`` (UTC), or ``-``."""
    if not text:
        return "-"
    from datetime import datetime, timezone

    return datetime.fromisoformat(text).astimezone(timezone.utc).strftime("%Y-%m-%d %H:%M:%SZ")


def cmd_keys_list(args) -> int:
    settings = _settings(args)
    if _keys_over_http(args, settings):
        with _api_client(settings) as api:
            keys = api.list_keys()
    else:
        store, engine = _key_store(settings)
        try:
            keys = [info.to_dict() for info in store.describe()]
        finally:
            engine.dispose()
    if args.json:
        print(json.dumps(keys, indent=1))
        return 0
    header = ("PREFIX", "SCOPE", "NAME", "CREATED", "LAST USED", "REVOKED")
    rows = [(k["prefix"], k["scope"], k["name"], _when(k["created_at"]), _when(k["last_used_at"]),
             _when(k["revoked_at"])) for k in keys]
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    for row in (header, *rows):
        print("  ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip())
    if not rows:
        print("(no keys)", file=sys.stderr)
    return 0


def cmd_keys_revoke(args) -> int:
    settings = _settings(args)
    if _keys_over_http(args, settings):
        with _api_client(settings) as api:
            info = api.revoke_key(args.prefix)
    else:
        store, engine = _key_store(settings)
        try:
            now = store.revoke(args.prefix)
            info = {**store.info(args.prefix).to_dict(), "revoked_now": now}
        except LookupError as exc:
            raise RuntimeFailure(str(exc)) from None
        finally:
            engine.dispose()
    if info["revoked_now"]:
        print(f"revoked {info['scope']} key {info['prefix']} ({info['name']}): its calls and open streams "
              f"end within the servers' key cache (VPRLOC_KEY_CACHE_S)")
    else:
        print(f"{info['scope']} key {info['prefix']} ({info['name']}) was already revoked at "
              f"{_when(info['revoked_at'])}")
    return 0


def _read_upload(folder: str):
    from .vpr.datasets import list_images

    return [(p.name, p.read_bytes()) for p in list_images(folder)]


def cmd_map_create(args) -> int:
    settings = _settings(args)
    if settings.http:
        with _api_client(settings) as api:
            info = api.create_map(args.name, _read_upload(args.reference))
        print(f"map {info['map']} version {info['version']}: {info['n_places']} places, status {info['status']}")
        return 0
    from .store import ModelsStore

    names = None
    if args.place_names:
        names = [line.strip() for line in Path(args.place_names).read_text().splitlines() if line.strip()]
    info = ModelsStore(settings.data_dir).create_version(args.name, _read_upload(args.reference), place_names=names)
    print(f"map {info.map} version {info.version}: {info.n_places} places, status {info.status}")
    return 0


def _technique_list(text: str | None, settings) -> tuple[str, ...]:
    if not text:
        return tuple(settings.default_techniques)
    return tuple(t.strip() for t in text.split(",") if t.strip())


def cmd_map_train(args) -> int:
    settings = _settings(args)
    techniques = _technique_list(args.techniques, settings)
    say = Reporter(args.quiet)
    if settings.http:
        with _api_client(settings) as api:
            job = api.train_map(args.name, args.version, techniques, params=args.params, seed=args.seed)
            print(f"training job {job['id']} queued for map {job['map']} v{job['version']}: "
                  f"{_dashboard_url(settings, job)}")
            if not args.wait:
                print(f"follow it with: vprloc jobs logs {job['id']} --follow", file=sys.stderr)
                return 0
            job = _follow_job(api, job["id"], say)
            print(f"training job {job['id']}: {job['status']}" + (f": {job['error']}" if job["error"] else ""))
            return 0 if job["status"] == "succeeded" else 1
    local = _Local(settings)
    try:
        return _train_here(local, args.name, args.version, techniques, args.seed, say, args.params)
    finally:
        local.close()


def _train_here(local, name: str, version: int | None, techniques: tuple[str, ...], seed: int, say,
                params: dict | None = None) -> int:
    """A local training, recorded as a job of this process (``vprloc jobs list`` shows it like a
    server's): the row is born running, heart-beats from a thread, keeps the throttled log tail,
    and ``vprloc jobs cancel ID`` from another shell stops it between epochs."""
    import threading

    from .db.models import JobKind, JobStatus
    from .jobs import catalog, manage
    from .jobs.queue import JobQueue, executor_id
    from .jobs.worker import JobCancelled, _Reporter

    from .vpr.techniques import check_trainable

    check_trainable(list(techniques), params or {})  # ValueError: one line, exit 2, before anything is looked up
    store, db = local.store, local.db
    info = store.versions(name)[-1] if version is None else store.version_info(name, version)
    if info.ready:
        raise CLIError(f"map '{info.map}' v{info.version} is already trained (a ready version is immutable); "
                       "create a new version to train again")
    busy = [j for j in manage.active_jobs_on(db, info.map, info.version) if j.kind == JobKind.TRAIN]
    if busy:
        raise RuntimeFailure(f"map '{info.map}' v{info.version} already has training job {busy[0].id}")
    version_id = catalog.sync_version(db, info).id
    queue, worker = JobQueue(db), executor_id()
    record = {"map": info.map, "version": info.version, "techniques": list(techniques), "params": params or {},
              "seed": seed}
    job = queue.start_here(JobKind.TRAIN, record, worker, map_version_id=version_id)
    from .jobs import ExecutorSettings

    config = ExecutorSettings()
    reporter = _Reporter(queue, job.id, worker, config.progress_interval_s)
    reporter.log(f"training map '{info.map}' v{info.version} here ({worker}): {', '.join(techniques)}")
    say.line(f"training job {job.id}: map '{info.map}' v{info.version}, {', '.join(techniques)}")
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(config.heartbeat_s):
            if queue.heartbeat(job.id, worker):
                reporter.cancelled.set()

    threading.Thread(target=beat, daemon=True).start()

    def progress(fraction: float, stage: str, message: str) -> None:
        say(f"{stage}: {message}", fraction)
        reporter(fraction, stage, message)

    status, error = JobStatus.SUCCEEDED, None
    try:
        result = store.train_version(info.map, info.version, techniques=techniques, params=params or {}, seed=seed,
                                     progress=progress)
    except JobCancelled:
        status, error, result = JobStatus.CANCELLED, "cancelled on request", None
    except BaseException as exc:
        status, error, result = JobStatus.FAILED, str(exc) or type(exc).__name__, None
        stop.set()
        _finish_here(queue, store, db, job.id, worker, reporter, status, error, info, None)
        raise
    finally:
        stop.set()
        say.close()
    summary = None if result is None else {"map": result.map, "version": result.version, "status": result.status}
    _finish_here(queue, store, db, job.id, worker, reporter, status, error, info, summary)
    if status == JobStatus.CANCELLED:
        raise RuntimeFailure(f"training job {job.id} cancelled; map '{info.map}' v{info.version} is not trained")
    print(f"map {result.map} version {result.version}: {result.status} ({', '.join(techniques)}); job {job.id}")
    return 0


def _finish_here(queue, store, db, job_id, worker, reporter, status, error, info, result) -> None:
    from .jobs import catalog

    reporter.log(status.value + (f": {error}" if error else ""))
    queue.finish(job_id, worker, status, result=result, error=error, message=error or "done", log_tail=reporter.tail)
    from .store import StoreError

    try:
        catalog.sync_version(db, store.version_info(info.map, info.version))
    except StoreError:  # the version went away meanwhile: no row to bring in step
        return


def _dashboard_url(settings, job: dict) -> str:
    kind = "evaluations" if job.get("kind") == "evaluate" else "jobs"
    return f"{settings.http.rstrip('/')}/ui/{kind}/{job['id']}"


def _follow_job(api, job_id: int, say, poll_s: float = 1.0) -> dict:
    """Poll a job until it ends, showing its progress (a bar on a terminal, throttled lines otherwise)."""
    def show(job: dict) -> None:
        done = round(100 * job["progress"])
        say(f"job {job_id} {done}% {job['stage'] or job['status']}: {job['message'] or ''}".rstrip(" :"),
            job["progress"])

    try:
        return api.wait_job(job_id, on_change=show, poll_s=poll_s)
    finally:
        say.close()


# -- managing what was made: maps and jobs -----------------------------------------------------------
class RuntimeFailure(Exception):
    """An expected failure that is not a usage error (a refused delete, a failed job): one line, exit 1."""


class _Local:
    """The management verbs on the data directory and its database directly (no server).

    The embedded SQLite default migrates itself; a ``--database-url`` must be migrated already
    (``vprloc migrate``). A running server's live sessions are not visible from here: deleting a
    version a robot streams against is refused only through ``--http``.
    """

    def __init__(self, settings) -> None:
        from .store import ModelsStore

        self.settings = settings
        self.store = ModelsStore(settings.data_dir)
        self._engine = None
        self._db = None

    @property
    def db(self):
        if self._db is None:
            from .db.engine import make_engine, migrate, session_factory

            Path(self.settings.data_dir).mkdir(parents=True, exist_ok=True)
            url = self.settings.resolved_database_url
            if self.settings.database_url is None:
                migrate(url)
            self._engine = make_engine(url)
            self._db = session_factory(self._engine)
        return self._db

    def close(self) -> None:
        if self._engine is not None:
            self._engine.dispose()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def list_maps(self) -> list[dict]:
        return [self.get_map(name) for name in self.store.list_maps()]

    def get_map(self, name: str) -> dict:
        from .api.schemas import VersionOut

        versions = self.store.versions(name)
        ready = [v.version for v in versions if v.ready]
        return {"name": name, "versions": [VersionOut.of(v).model_dump(mode="json") for v in versions],
                "ready_version": max(ready) if ready else None}

    def delete_map(self, name: str) -> None:
        from .jobs import manage

        manage.delete_map(self.store, self.db, name)

    def delete_version(self, name: str, version: int) -> None:
        from .jobs import manage

        manage.delete_version(self.store, self.db, name, version)

    def list_jobs(self, kind=None, status=None, map_name=None, limit=50) -> list[dict]:
        from sqlalchemy import select

        from .db.models import Job, JobKind, JobStatus

        query = select(Job).order_by(Job.created_at.desc(), Job.id.desc())
        if kind:
            query = query.where(Job.kind == JobKind(kind))
        if status:
            query = query.where(Job.status == JobStatus(status))
        with self.db() as session:
            jobs = [j for j in session.scalars(query) if map_name is None or (j.params or {}).get("map") == map_name]
        return [self._out(j) for j in jobs[:limit]]

    def job(self, job_id: int) -> dict:
        from .db.models import Job
        from .jobs.manage import JobNotFound

        with self.db() as session:
            job = session.get(Job, job_id)
        if job is None:
            raise JobNotFound(f"no job {job_id}")
        return self._out(job)

    def cancel_job(self, job_id: int) -> dict:
        from .jobs.queue import JobQueue

        job = self.job(job_id)
        if job["status"] not in ("queued", "running"):
            raise RuntimeFailure(f"job {job_id} has already {job['status']}")
        JobQueue(self.db).cancel(job_id)
        return self.job(job_id)

    def delete_job(self, job_id: int) -> None:
        from .jobs import manage

        manage.delete_job(self.db, job_id, Path(self.settings.data_dir))

    @staticmethod
    def _out(job) -> dict:
        from .api.schemas import JobOut
        from .db.models import utcnow

        return JobOut.of(job, utcnow()).model_dump(mode="json")


class _Remote:
    """The same verbs through the HTTP API (``--http``)."""

    def __init__(self, settings) -> None:
        self.api = _api_client(settings)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.api.close()

    def list_maps(self) -> list[dict]:
        return self.api.list_maps()

    def get_map(self, name: str) -> dict:
        return self.api.get_map(name)

    def delete_map(self, name: str) -> None:
        self.api.delete_map(name)

    def delete_version(self, name: str, version: int) -> None:
        self.api.delete_version(name, version)

    def list_jobs(self, kind=None, status=None, map_name=None, limit=50) -> list[dict]:
        return self.api.list_jobs(kind=kind, status=status, map_name=map_name, limit=limit)

    def job(self, job_id: int) -> dict:
        return self.api.job(job_id)

    def cancel_job(self, job_id: int) -> dict:
        return self.api.cancel_job(job_id)

    def delete_job(self, job_id: int) -> None:
        self.api.delete_job(job_id)


def _manager(args):
    """Where a management verb acts: the server's API with ``--http`` (or VPRLOC_HTTP), else the data
    directory and database directly."""
    settings = _settings(args)
    direct = bool(getattr(args, "data_dir", None) or getattr(args, "database_url", None))
    if getattr(args, "http", None) and direct:
        raise CLIError("give either --http URL (through the server's API) or --data-dir/--database-url "
                       "(the files directly), not both")
    if settings.http and not direct:
        return _Remote(settings)
    return _Local(settings)


def _table(header: Sequence[str], rows: Sequence[Sequence[str]], empty: str) -> None:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    if not rows:
        print(empty)
        return
    for row in (header, *rows):
        print("  ".join(v.ljust(w) for v, w in zip(row, widths)).rstrip())


def _size(n: int | None) -> str:
    if not n:
        return "-"
    size = float(n)
    for unit in ("B", "KB", "MB"):
        if size < 1024:
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    return f"{size:.1f} GB"


def cmd_map_list(args) -> int:
    with _manager(args) as where:
        maps = where.list_maps()
    if args.json:
        print(json.dumps(maps, indent=1))
        return 0
    rows = []
    for m in maps:
        newest = m["versions"][-1] if m["versions"] else None
        rows.append((m["name"], str(len(m["versions"])), f"v{m['ready_version']}" if m["ready_version"] else "-",
                     f"v{newest['version']} {newest['status']}" if newest else "-",
                     str(newest["n_places"]) if newest else "-",
                     ",".join(newest["techniques"]) if newest and newest["techniques"] else "-"))
    _table(("MAP", "VERSIONS", "SERVING", "NEWEST", "PLACES", "TECHNIQUES"), rows,
           "no maps yet: vprloc map create NAME --reference DIR")
    return 0


def cmd_map_show(args) -> int:
    with _manager(args) as where:
        m = where.get_map(args.name)
    if args.json:
        print(json.dumps(m, indent=1))
        return 0
    serving = f"robots localize against v{m['ready_version']}" if m["ready_version"] else "no version is ready yet"
    print(f"map {m['name']}: {len(m['versions'])} version(s), {serving}")
    rows = []
    for v in m["versions"]:
        size = sum(t.get("bytes") or 0 for t in v["techniques"].values())
        techniques = ", ".join(f"{name} {t['fit_seconds']:.1f}s" if t.get("fit_seconds") is not None else name
                               for name, t in v["techniques"].items()) or "-"
        rows.append((f"v{v['version']}", v["status"], str(v["n_places"]), _when(v["created_at"]), _size(size),
                     techniques + (f" ({v['error']})" if v.get("error") else "")))
    _table(("VERSION", "STATUS", "PLACES", "CREATED", "MODELS", "TECHNIQUES (fit time)"), rows, "(no versions)")
    return 0


def cmd_map_delete(args) -> int:
    with _manager(args) as where:
        if args.version is not None:
            where.delete_version(args.name, args.version)
            print(f"deleted map {args.name} v{args.version}")
        else:
            where.delete_map(args.name)
            print(f"deleted map {args.name} and all its versions")
    return 0


def _job_row(j: dict) -> tuple[str, ...]:
    target = f"{j['map']} v{j['version']}" if j.get("map") else "-"
    took = f"{j['run_seconds']:.0f}s" if j.get("run_seconds") is not None else "-"
    state = j["status"] + (" (cancel requested)" if j["cancel_requested"] and j["status"] == "running" else "")
    return (str(j["id"]), j["kind"], state, target, f"{round(100 * j['progress'])}%", took,
            _when(j["created_at"]), (j["error"] or j["stage"] or "")[:60])


def cmd_jobs_list(args) -> int:
    with _manager(args) as where:
        jobs = where.list_jobs(kind=args.kind, status=args.status, map_name=args.map, limit=args.limit)
    if args.json:
        print(json.dumps(jobs, indent=1))
        return 0
    _table(("ID", "KIND", "STATUS", "MAP", "DONE", "RAN", "CREATED", "STAGE / ERROR"), [_job_row(j) for j in jobs],
           "no jobs")
    return 0


def cmd_jobs_show(args) -> int:
    with _manager(args) as where:
        j = where.job(args.id)
    if args.json:
        print(json.dumps(j, indent=1))
        return 0
    target = f"map {j['map']} v{j['version']}" if j.get("map") else "no map"
    print(f"job {j['id']}: {j['kind']} {target}, {j['status']}, {round(100 * j['progress'])}% "
          f"(attempt {j['attempts']} of {j['max_attempts']})")
    print(f"  stage:    {j['stage'] or '-'}: {j['message'] or ''}".rstrip())
    print(f"  created:  {_when(j['created_at'])}   started: {_when(j['started_at'])}   "
          f"finished: {_when(j['finished_at'])}")
    if j.get("params", {}).get("techniques"):
        print(f"  techniques: {', '.join(j['params']['techniques'])}")
    if j.get("params", {}).get("methods"):
        print(f"  methods:  {', '.join(j['params']['methods'])}")
    if j["error"]:
        print(f"  error:    {j['error']}")
    print(f"  log:      vprloc jobs logs {j['id']}")
    return 0


def cmd_jobs_cancel(args) -> int:
    with _manager(args) as where:
        j = where.cancel_job(args.id)
    if j["status"] == "cancelled":
        print(f"job {j['id']} cancelled")
    else:
        print(f"job {j['id']}: cancel requested; it stops at its next progress report")
    return 0


def cmd_jobs_delete(args) -> int:
    with _manager(args) as where:
        where.delete_job(args.id)
    print(f"deleted job {args.id}")
    return 0


def new_log_lines(seen: list[str], tail: list[str]) -> list[str]:
    """The lines of a job's log ``tail`` (a rolling window) after the last one already printed (log
    lines carry their elapsed time, so a line repeats only by accident)."""
    if seen and seen[-1] in tail:
        return tail[len(tail) - tail[::-1].index(seen[-1]):]
    return tail


def cmd_jobs_logs(args) -> int:
    with _manager(args) as where:
        printed: list[str] = []
        while True:
            j = where.job(args.id)
            lines = (j["log_tail"] or "").splitlines()
            for line in new_log_lines(printed, lines):
                print(line, flush=True)
            printed = lines
            if not args.follow or j["status"] in ("succeeded", "failed", "cancelled"):
                break
            time.sleep(args.poll_s)
    if args.follow:
        print(f"job {j['id']} {j['status']}" + (f": {j['error']}" if j["error"] else ""), file=sys.stderr)
        return 0 if j["status"] == "succeeded" else 1
    return 0


def cmd_map_extend(args) -> int:
    settings = _settings(args)
    if settings.http:  # upload the new places as a version extending the base, then train it like the base
        with _api_client(settings) as api:
            versions = api.get_map(args.name)["versions"]
            ready = [v for v in versions if v["status"] == "ready"]
            base = next((v for v in versions if v["version"] == args.base_version), None) if args.base_version \
                else (ready[-1] if ready else None)
            if base is None or base["status"] != "ready":
                which = f"v{args.base_version} is not a ready version" if args.base_version else "no ready version"
                raise CLIError(f"map {args.name}: {which} to extend")
            created = api.create_map(args.name, _read_upload(args.reference), extends=base["version"])
            params = {n: {k: v for k, v in t["params"].items() if k != "indices_sha"}
                      for n, t in base["techniques"].items()}
            job = api.train_map(args.name, created["version"], list(base["techniques"]), params)
            print(f"map {args.name} version {created['version']}: {created['n_places']} places "
                  f"({created['description']}); training job {job['id']} queued")
            if args.wait:
                job = api.wait_job(job["id"], progress=Reporter(args.quiet))
                print(f"training job {job['id']}: {job['status']}")
                return 0 if job["status"] == "succeeded" else 1
        return 0
    from .store import ModelsStore

    say = Reporter(args.quiet)
    t0 = time.perf_counter()
    info = ModelsStore(settings.data_dir).extend_version(
        args.name, _read_upload(args.reference), base_version=args.base_version,
        progress=lambda frac, stage, msg: say(f"{stage}: {msg} ({frac:.0%})"))
    print(f"map {info.map} version {info.version}: {info.status}, {info.n_places} places "
          f"({info.description}) in {time.perf_counter() - t0:.1f} s")
    return 0


def cmd_worker(args) -> int:
    """Run the job executor on its own (another machine sharing the database and models store)."""
    import logging
    import signal

    from .db.engine import ensure_schema
    from .jobs import make_executor

    settings = _settings(args)
    Path(settings.data_dir).mkdir(parents=True, exist_ok=True)
    migrated = ensure_schema(settings.resolved_database_url)  # an empty or older schema: to head, under the lock
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    if migrated:
        print(f"vprloc worker: {migrated}", file=sys.stderr, flush=True)
    overrides = {"concurrency": args.concurrency} if args.concurrency else {}
    executor = make_executor(settings.resolved_database_url, settings.data_dir, _executor_settings(args, **overrides))
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: executor.request_stop())
    print(f"vprloc worker: running jobs from {settings.data_dir} {executor.describe()} "
          f"({executor.settings.concurrency} at a time)", flush=True)
    executor.run_forever()
    executor.stop()
    print("vprloc worker: stopped (running jobs requeued)", flush=True)
    return 0


def cmd_localize(args) -> int:
    from .vpr.datasets import list_images

    settings = _settings(args)
    files = list_images(args.query)
    say = Reporter(args.quiet)
    frames = []
    options = {}
    if args.techniques:
        options["techniques"] = _technique_list(args.techniques, settings)
    if args.budget_ms:
        options["latency_budget_ms"] = args.budget_ms
    if args.method:
        options["method"] = args.method
    with _grpc_client(settings) as client:
        with client.session(args.robot_id, args.map, reset=not args.resume, **options) as session:
            say(f"session {session.info['session_id']} on {args.map} v{session.info['map_version']} "
                f"({session.info['n_places']} places, techniques {', '.join(session.info['techniques'])})")
            for i, path in enumerate(files):
                answer = session.localize(path.read_bytes())
                frames.append(answer)
                if "error" in answer:
                    say(f"frame {answer['seq']}: {answer['error']}: {answer['message']}")
                elif i % 25 == 0 or i == len(files) - 1:
                    say(f"frame {i + 1}/{len(files)}: place {answer['place_index']} ({answer['technique']}, "
                        f"{answer['latency_ms']:.1f} ms)")
            for move in getattr(session, "failovers", ()):  # every one, never throttled away
                say.line(f"frame {move['seq']}: {move['from']} failed; resumed on {move['to']} after "
                         f"{move['seconds']:.1f} s ({move['frames']} frames kept)")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"frames": frames}, indent=1))
    answered = [f for f in frames if "error" not in f]
    print(f"{len(answered)}/{len(frames)} frames answered")
    if args.tolerance is not None or args.ground_truth:
        from .vpr.metrics import GroundTruth

        matches = [f.get("place_index", -1) for f in frames]
        n_ref = max(max(matches) + 1, len(frames))
        gt = (GroundTruth.from_json(args.ground_truth) if args.ground_truth
              else GroundTruth.from_tolerance(len(frames), n_ref, args.tolerance))
        correct = sum(gt.is_correct(q, m) for q, m in enumerate(matches) if m >= 0)
        print(f"R@1 {correct / len(frames):.3f}")
    return 0


def cmd_demo(args) -> int:
    from .demo import run_demo

    return run_demo(_settings(args), places=args.places, once=args.once, seed=args.seed, say=Reporter(args.quiet))


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got '{text}'") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative number, got {value}")
    return value


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got '{text}'") from None
    if not value >= 0:  # also refuses nan
        raise argparse.ArgumentTypeError(f"expected a non-negative number, got {text}")
    return value


def _count(text: str) -> int:
    value = _positive_int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {value}")
    return value


def _positive_float(text: str) -> float:
    value = _non_negative_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text}")
    return value


def _technique_params(text: str) -> dict:
    """``--params``: a JSON object {technique: {parameter: value}}."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise argparse.ArgumentTypeError(f"not JSON ({exc})") from None
    if not isinstance(value, dict) or not all(isinstance(v, dict) for v in value.values()):
        raise argparse.ArgumentTypeError('expected {"technique": {"parameter": value}}')
    return value


def _slice(text: str) -> tuple[int, int]:
    try:
        start, end = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:END, got '{text}'") from None
    if not 0 <= start < end:
        raise argparse.ArgumentTypeError(f"need 0 <= START < END, got {start}:{end}")
    return start, end


def client_tls_flags(p) -> None:
    """TLS flags of every verb that talks to a server (``--grpc`` / ``--http``)."""
    p.add_argument("--tls-ca", metavar="FILE",
                   help="CA bundle, PEM, the server's certificate must chain to (VPRLOC_TLS_CA): gRPC uses TLS, "
                        "--http must be https://")
    p.add_argument("--tls-client-cert", metavar="FILE",
                   help="this client's certificate, PEM, for a server with a client CA (VPRLOC_TLS_CLIENT_CERT)")
    p.add_argument("--tls-client-key", metavar="FILE", help="its private key, PEM (VPRLOC_TLS_CLIENT_KEY)")


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line, pointing at the verb's ``--help`` (not argparse's usage block)."""

    def error(self, message: str):
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="vprloc", description="Visual place recognition localization service")
    sub = parser.add_subparsers(dest="command", required=True)

    ev = sub.add_parser("eval", help="evaluate VPR methods side by side on a reference/query pair")
    src = ev.add_argument_group("data (one of)")
    src.add_argument("--reference", help="folder of reference images (route order = filename order)")
    src.add_argument("--query", help="folder of query images (filename order)")
    src.add_argument("--precomputed", help="folder of <Technique>.npy similarity matrices (queries x references)")
    src.add_argument("--synthetic", type=_positive_int, metavar="N",
                     help="a synthetic demo route of N places (two traversals generated from --seed)")
    gt = ev.add_mutually_exclusive_group()
    gt.add_argument("--tolerance", type=_positive_int, metavar="K",
                    help="aligned traversals: query q matches references q-K..q+K")
    gt.add_argument("--ground-truth", metavar="FILE", help='JSON {"query_to_reference": [[...], ...]}')
    ev.add_argument("--methods", required=True,
                    help="comma-separated: drosonet, voting, region_drosonet, flynet, hog, cohog, sad, "
                         "precomputed names, sic(t), seqslam(t), music(t1,t2), a_music(t1,t2[;budget_ms=X]), "
                         "mpf(t1,t2)")
    ev.add_argument("--slice", type=_slice, metavar="START:END",
                    help="use places START..END-1 of both traversals (e.g. Nordland's dev block 1000:2000)")
    ev.add_argument("--seed", type=_positive_int, default=0, help="seed of the trained techniques (default 0)")
    ev.add_argument("--json", metavar="OUT", help="write the results as JSON")
    ev.add_argument("--plot", metavar="PNG", help="write the PR curves of all methods")
    ev.add_argument("--plot-selection", metavar="PNG", help="write the technique chosen per frame (MuSIC/A-MuSIC)")
    ev.add_argument("--quiet", action="store_true", help="no progress on stderr")
    api = ev.add_argument_group("through the HTTP API (an evaluation job against a stored map)")
    api.add_argument("--http", help="HTTP API base URL (VPRLOC_HTTP): submit an evaluation job instead")
    api.add_argument("--key", help="API key (VPRLOC_API_KEY), operator scope (admin for --query-on-server)")
    api.add_argument("--map", help="the map to evaluate against (its references and trained models)")
    api.add_argument("--map-version", type=_positive_int, help="default: the newest version")
    api.add_argument("--query-on-server", action="store_true",
                     help="--query names a folder on the server instead of one to upload (admin key)")
    client_tls_flags(api)
    ev.set_defaults(func=cmd_eval)

    def server_flags(p, ports=True):
        p.add_argument("--data-dir", help="models store and SQLite file (VPRLOC_DATA_DIR; default ./models_store)")
        p.add_argument("--database-url", help="SQLAlchemy URL (VPRLOC_DATABASE_URL; default SQLite in --data-dir)")
        if ports:
            p.add_argument("--host", help="bind address (VPRLOC_HOST; default 127.0.0.1)")
            p.add_argument("--http-port", type=_positive_int, help="HTTP port (VPRLOC_HTTP_PORT; default 8000)")
            p.add_argument("--grpc-port", type=_positive_int, help="gRPC port (VPRLOC_GRPC_PORT; default 50051)")

    def executor_flags(p):
        p.add_argument("--executor", choices=["local", "ray"],
                       help="run jobs in local worker processes or on a Ray cluster (VPRLOC_JOBS_EXECUTOR; "
                            "default: ray when RAY_ADDRESS is set, else local)")
        p.add_argument("--ray-address", help="Ray cluster address host:port (RAY_ADDRESS; default 'auto': "
                                             "a cluster started on this machine with `ray start`)")

    def client_flags(p):
        p.add_argument("--grpc", help="gRPC target HOST:PORT, or several separated by commas: a stream fails "
                       "over between them (VPRLOC_GRPC; default 127.0.0.1:50051)")
        p.add_argument("--http", help="HTTP API base URL (VPRLOC_HTTP): act through the server's API")
        p.add_argument("--key", help="API key (VPRLOC_API_KEY)")
        p.add_argument("--quiet", action="store_true", help="no progress on stderr")
        client_tls_flags(p)

    sv = sub.add_parser("serve", help="run the server: gRPC localization and the HTTP API in one process")
    server_flags(sv)
    sv.add_argument("--no-auth", action="store_true", help="accept calls without API keys (local experiments only)")
    tls = sv.add_argument_group("TLS (gRPC, HTTP API and dashboard)")
    tls.add_argument("--tls-cert", metavar="FILE", help="server certificate chain, PEM (VPRLOC_TLS_CERT); "
                                                        "with --tls-key both ports serve TLS only")
    tls.add_argument("--tls-key", metavar="FILE", help="its private key, PEM, unencrypted (VPRLOC_TLS_KEY)")
    tls.add_argument("--tls-client-ca", metavar="FILE",
                     help="CA bundle, PEM (VPRLOC_TLS_CLIENT_CA): mutual TLS, every client needs a certificate "
                          "signed by it")
    tls.add_argument("--insecure", action="store_true", default=None,
                     help="allow plaintext on a --host other than loopback (VPRLOC_INSECURE=1); "
                          "without TLS that is refused")
    sv.add_argument("--process-techniques", help="techniques to score in worker processes, decode included, "
                                                  "outside the server's GIL, e.g. region_drosonet "
                                                  "(VPRLOC_PROCESS_TECHNIQUES; default: none, threads)")
    sv.add_argument("--dataset-root", action="append", metavar="DIR",
                    help="a folder under which admins' evaluations may read server-side queries (query_path); "
                         "repeatable (VPRLOC_DATASET_ROOTS, ':'-separated; default: none, query_path refused)")
    sv.add_argument("--technique-processes", type=_positive_int,
                    help="worker processes per such technique (VPRLOC_TECHNIQUE_PROCESSES; default 2)")
    sv.add_argument("--max-batch", type=_count,
                    help="frames of different robots waiting for the same technique and map version scored "
                         "together, at most (only where batch scores equal single-frame ones bit for bit); 1: each "
                         "frame alone (VPRLOC_MAX_BATCH; default 16)")
    sv.add_argument("--max-batch-delay-us", type=_positive_int,
                    help="microseconds a worker waits after a batch's first frame for more; 0: it takes what is "
                         "waiting (VPRLOC_MAX_BATCH_DELAY_US; default 0)")
    sv.add_argument("--max-frame-age-ms", type=_non_negative_float,
                    help="a streamed frame that waited this long for the technique workers gets a STALE "
                         "error answer instead of a late match; 0: never (VPRLOC_MAX_FRAME_AGE_MS; default 250)")
    sv.add_argument("--max-decodes", type=_count,
                    help="frame and upload decodes running at once; more wait (VPRLOC_MAX_DECODES; default: "
                         "the number of cores)")
    sv.add_argument("--session-candidates", type=_positive_int, metavar="M",
                    help="places SIC keeps per frame and technique in a session; 0: whole vectors "
                         "(VPRLOC_SESSION_CANDIDATES; default: whole vectors up to 20 000 places, 200 above)")
    sv.add_argument("--max-streams-per-key", type=_count,
                    help="concurrent streams (and LocalizeOnce calls) per API key; more get RESOURCE_EXHAUSTED "
                         "(VPRLOC_MAX_STREAMS_PER_KEY; default 16)")
    sv.add_argument("--stream-idle-s", type=_non_negative_float,
                    help="a stream that sends nothing for this long is closed with DEADLINE_EXCEEDED; 0: never "
                         "(VPRLOC_STREAM_IDLE_S; default 30)")
    sv.add_argument("--key-cache-s", type=_positive_float,
                    help="a verified API key is trusted this long: a revoked key's calls and open streams end "
                         "within it (VPRLOC_KEY_CACHE_S; default 5)")
    sv.add_argument("--session-checkpoint-s", type=_positive_float,
                    help="changed sessions are written to the data dir this often, so a crash costs at most "
                         "this much sequence state (VPRLOC_SESSION_CHECKPOINT_S; default 5)")
    sv.add_argument("--session-store", metavar="URL",
                    help="redis://HOST:PORT/DB: sessions shared by every replica on that Redis, so a robot "
                         "resumes on any of them (VPRLOC_SESSION_STORE; default: in this process, checkpointed "
                         "to the data dir)")
    sv.add_argument("--session-store-prefix", metavar="PREFIX",
                    help="with --session-store: prefix of its keys (VPRLOC_SESSION_STORE_PREFIX; default vprloc:)")
    sv.add_argument("--session-lease-ms", type=_count,
                    help="with --session-store: a replica's hold on a robot lapses this long after its last "
                         "frame, so a killed replica's robots resume elsewhere within it (VPRLOC_SESSION_LEASE_MS; "
                         "default 3000)")
    sv.add_argument("--session-write-every", type=_count,
                    help="with --session-store: write a session through every this many frames "
                         "(VPRLOC_SESSION_WRITE_EVERY; default 1)")
    executor_flags(sv)
    sv.set_defaults(func=cmd_serve)

    mg = sub.add_parser("migrate", help="bring the database schema to the latest migration")
    server_flags(mg, ports=False)
    mg.set_defaults(func=cmd_migrate)

    keys = sub.add_parser("keys", help="API keys").add_subparsers(dest="keys_command", required=True)

    def keys_flags(p):
        server_flags(p, ports=False)
        p.add_argument("--http", help="HTTP API base URL (VPRLOC_HTTP): act through the server's admin routes "
                                      "instead of the database")
        p.add_argument("--key", help="with --http: an admin API key (VPRLOC_API_KEY)")
        client_tls_flags(p)

    kc = keys.add_parser("create", help="create a key; prints it once, on the last line")
    kc.add_argument("--scope", required=True, choices=["metrics", "robot", "operator", "admin"],
                    help="metrics: read /metrics only (a Prometheus scrape key); robot: localize; operator: also "
                         "maps and jobs; admin: also keys and server-side dataset folders")
    kc.add_argument("--name", help="a label for the key")
    keys_flags(kc)
    kc.set_defaults(func=cmd_keys_create)
    kl = keys.add_parser("list", help="list keys: prefix, scope, name, created, last used, revoked (never the key)")
    kl.add_argument("--json", action="store_true", help="print JSON instead of a table")
    keys_flags(kl)
    kl.set_defaults(func=cmd_keys_list)
    kr = keys.add_parser("revoke", help="revoke a key: its calls and open streams end within seconds")
    kr.add_argument("prefix", metavar="PREFIX", help="the key's prefix as `vprloc keys list` shows it (or the key)")
    keys_flags(kr)
    kr.set_defaults(func=cmd_keys_revoke)

    maps = sub.add_parser("map", help="maps: create, train, list, show, delete").add_subparsers(
        dest="map_command", required=True)
    mc = maps.add_parser("create", help="create a new map version from a folder of reference images")
    mc.add_argument("name")
    mc.add_argument("--reference", required=True, help="folder of reference images (route order = filename order)")
    mc.add_argument("--place-names", help="text file, one place name per line (default: the file names)")
    server_flags(mc, ports=False)
    client_flags(mc)
    mc.set_defaults(func=cmd_map_create)
    mt = maps.add_parser("train", help="train a map version's techniques")
    mt.add_argument("name")
    mt.add_argument("--version", type=_positive_int, help="default: the newest version")
    mt.add_argument("--techniques", help="comma-separated (default: VPRLOC_DEFAULT_TECHNIQUES)")
    mt.add_argument("--seed", type=_positive_int, default=0)
    mt.add_argument("--params", type=_technique_params, metavar="JSON",
                    help='per-technique parameters, e.g. \'{"region_drosonet": {"epochs": 40}}\' '
                         '(checked before training)')
    mt.add_argument("--wait", action="store_true", help="with --http: follow the job's progress until it ends")
    server_flags(mt, ports=False)
    client_flags(mt)
    mt.set_defaults(func=cmd_map_train)

    me = maps.add_parser("extend", help="a new version: the newest ready version's places plus new ones")
    me.add_argument("name")
    me.add_argument("--reference", required=True,
                    help="folder of the new places' images (route order = filename order)")
    me.add_argument("--base-version", type=_positive_int, help="default: the newest ready version")
    me.add_argument("--wait", action="store_true", help="with --http: wait for the training job to finish")
    server_flags(me, ports=False)
    client_flags(me)
    me.set_defaults(func=cmd_map_extend)

    def manage_flags(p, json_flag=True):
        server_flags(p, ports=False)
        p.add_argument("--http", help="HTTP API base URL (VPRLOC_HTTP): act through the server's API "
                                      "instead of the data directory")
        p.add_argument("--key", help="with --http: an operator API key (VPRLOC_API_KEY)")
        if json_flag:
            p.add_argument("--json", action="store_true", help="print JSON (for scripts) instead of text")
        client_tls_flags(p)

    ml = maps.add_parser("list", help="list maps: versions, the one robots use, the newest one's state")
    manage_flags(ml)
    ml.set_defaults(func=cmd_map_list)
    ms = maps.add_parser("show", help="a map's versions: status, places, models, fit times")
    ms.add_argument("name")
    manage_flags(ms)
    ms.set_defaults(func=cmd_map_show)
    md = maps.add_parser("delete", help="delete a map (or one --version); refused while in use")
    md.add_argument("name")
    md.add_argument("--version", type=_count, help="delete only this version")
    manage_flags(md, json_flag=False)
    md.set_defaults(func=cmd_map_delete)

    jobs = sub.add_parser("jobs", help="training and evaluation jobs: list, show, logs, cancel, delete"
                          ).add_subparsers(dest="jobs_command", required=True)
    jl = jobs.add_parser("list", help="jobs, newest first")
    jl.add_argument("--kind", choices=["train", "evaluate"])
    jl.add_argument("--status", choices=["queued", "running", "succeeded", "failed", "cancelled"])
    jl.add_argument("--map", help="only jobs on this map")
    jl.add_argument("--limit", type=_count, default=20, help="at most this many (default 20)")
    manage_flags(jl)
    jl.set_defaults(func=cmd_jobs_list)
    for verb, func, text in (("show", cmd_jobs_show, "a job's state, stage, timings and error"),
                             ("cancel", cmd_jobs_cancel, "cancel a queued or running job"),
                             ("delete", cmd_jobs_delete, "delete a finished job (an evaluation with its results)"),
                             ("logs", cmd_jobs_logs, "print a job's log (--follow: until it ends)")):
        jp = jobs.add_parser(verb, help=text)
        jp.add_argument("id", type=_count, metavar="ID")
        manage_flags(jp, json_flag=verb == "show")
        if verb == "logs":
            jp.add_argument("--follow", "-f", action="store_true", help="keep printing new lines until the job ends")
            jp.add_argument("--poll-s", type=_positive_float, default=1.0, help=argparse.SUPPRESS)
        jp.set_defaults(func=func)

    wk = sub.add_parser("worker", help="run training and evaluation jobs from the shared database (no serving)")
    server_flags(wk, ports=False)
    wk.add_argument("--concurrency", type=_positive_int, help="jobs at once (VPRLOC_JOBS_CONCURRENCY; default 1)")
    executor_flags(wk)
    wk.set_defaults(func=cmd_worker)

    lo = sub.add_parser("localize", help="stream a folder of frames over gRPC as a robot would")
    lo.add_argument("--map", required=True)
    lo.add_argument("--query", required=True, help="folder of frames (filename order)")
    lo.add_argument("--json", metavar="OUT", help="write the per-frame answers")
    lo.add_argument("--robot-id", default="cli-robot")
    lo.add_argument("--techniques", help="comma-separated subset of the map's techniques")
    lo.add_argument("--method", choices=["a_music", "music", "single"])
    lo.add_argument("--budget-ms", type=float, help="A-MuSIC latency budget per frame")
    lo.add_argument("--resume", action="store_true", help="continue the robot's previous sequence")
    lgt = lo.add_mutually_exclusive_group()
    lgt.add_argument("--tolerance", type=_positive_int, help="print R@1 against aligned ground truth")
    lgt.add_argument("--ground-truth", help="print R@1 against a ground-truth JSON")
    client_flags(lo)
    lo.set_defaults(func=cmd_localize)

    dm = sub.add_parser("demo", help="synthetic route -> map -> training -> server -> a robot streaming over gRPC")
    dm.add_argument("--places", type=_positive_int, default=200)
    dm.add_argument("--seed", type=_positive_int, default=0)
    dm.add_argument("--once", action="store_true", help="exit after the robot's run instead of serving on")
    dm.add_argument("--quiet", action="store_true")
    server_flags(dm)
    dm.set_defaults(func=cmd_demo)
    return parser


#: Exit status of an expected failure that is not a usage error (a refusal, an unreachable server, a failed job).
EXIT_RUNTIME = 1
_KEY_HINT = "give an API key with --key KEY or VPRLOC_API_KEY"
_MIGRATE_HINT = "run `vprloc migrate` with the same --database-url (or --data-dir)"


def _known_error(exc: Exception) -> tuple[str, int] | None:
    """(one line, exit status) for a failure a user can meet, None for a bug."""
    import grpc

    if isinstance(exc, grpc.RpcError) and hasattr(exc, "code"):
        code = exc.code()
        text = f"{code.name}: {exc.details()}"
        if code == grpc.StatusCode.UNAUTHENTICATED:
            text += f" ({_KEY_HINT})"
        return text, EXIT_USAGE if code == grpc.StatusCode.INVALID_ARGUMENT else EXIT_RUNTIME
    from .http_client import ApiError

    if isinstance(exc, ApiError):
        text = str(exc) + (f" ({_KEY_HINT})" if exc.status == 401 else "")
        return text, EXIT_USAGE if exc.status in (400, 422) else EXIT_RUNTIME
    import httpx

    if isinstance(exc, httpx.TransportError):  # unreachable, refused, or a TLS handshake that failed
        where = f" {exc.request.url.scheme}://{exc.request.url.netloc.decode()}" if _has_request(exc) else ""
        return f"cannot talk to the HTTP API{where}: {str(exc) or type(exc).__name__}", EXIT_RUNTIME
    from .startup import StartupError

    if isinstance(exc, StartupError):  # a server started by another verb (demo): a taken port, a bad TLS file
        return str(exc), EXIT_RUNTIME
    from sqlalchemy import exc as sa_exc

    if isinstance(exc, sa_exc.DBAPIError):
        return _database_error(exc), EXIT_RUNTIME
    from .db.engine import SchemaTooNew

    if isinstance(exc, SchemaTooNew):
        return str(exc), EXIT_RUNTIME
    from .jobs.manage import JobActive, JobNotFound
    from .store import InvalidParameters, InvalidUpload, StoreError

    if isinstance(exc, (InvalidUpload, InvalidParameters)):
        return str(exc), EXIT_USAGE
    if isinstance(exc, (StoreError, JobActive, JobNotFound)):
        return str(exc), EXIT_RUNTIME
    return None


def _database_error(exc) -> str:
    """One line for a database failure: a schema missing or behind names ``vprloc migrate``."""
    text = str(getattr(exc, "orig", None) or exc).strip().splitlines()[0]
    lowered = text.lower()
    if "no such table" in lowered or "does not exist" in lowered and ("relation" in lowered or "column" in lowered) \
            or "no such column" in lowered or "undefined" in lowered:
        return f"the database has no vprloc tables or an older schema ({text}): {_MIGRATE_HINT}"
    if "connect" in lowered:
        return f"cannot connect to the database ({text}); check --database-url / VPRLOC_DATABASE_URL"
    return f"the database failed: {text}"


def _crash_report(exc: BaseException) -> str:
    """Write the traceback of an unexpected failure to a file; returns its path."""
    import tempfile
    import traceback

    folder = Path(tempfile.gettempdir()) / "vprloc"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"crash-{time.strftime('%Y%m%d-%H%M%S')}-{os.getpid()}.log"
    path.write_text("vprloc " + " ".join(sys.argv[1:]) + "\n" + "".join(traceback.format_exception(exc)))
    return str(path)


def _has_request(exc) -> bool:
    try:
        exc.request
    except RuntimeError:  # httpx raises when the error carries no request
        return False
    return True


#: Verbs that run techniques in this process (the rest never import torch: ``--help`` answers at once).
_COMPUTING = {"eval", "serve", "worker", "demo", ("map", "train")}


def _computes(args) -> bool:
    command = getattr(args, "command", None)
    return command in _COMPUTING or (command, getattr(args, "map_command", None)) in _COMPUTING


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "command", None) == "eval" and args.tolerance is None and args.ground_truth is None:
        if args.synthetic or args.http or args.map:
            # synthetic routes are aligned; an evaluation job defaults to tolerance 1 on the server
            args.tolerance = 1
        else:
            parser.error("eval needs --tolerance K or --ground-truth FILE")
    if _computes(args):
        import torch

        # Inference parallelises over queries and frames in our own threads; torch's intra-op pool only adds
        # wake-up latency on small ops (training raises it for its large GEMMs). See techniques/droso.py.
        torch.set_num_threads(1)
    try:
        return args.func(args)
    except CLIError as exc:
        print(f"vprloc: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except RuntimeFailure as exc:
        print(f"vprloc: error: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    except (ValueError, FileNotFoundError, NotADirectoryError, PermissionError, FileExistsError) as exc:
        print(f"vprloc: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # the machine's side: a full disk, a broken pipe, a device error
        print(f"vprloc: error: {exc}", file=sys.stderr)
        return EXIT_RUNTIME
    except KeyboardInterrupt:
        print("vprloc: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        known = _known_error(exc)
        if known is None:
            if os.environ.get("VPRLOC_TRACEBACK"):
                raise
            print(f"vprloc: internal error: {type(exc).__name__}: {' '.join(str(exc).split())[:200]} "
                  f"(traceback in {_crash_report(exc)}; please report it)", file=sys.stderr)
            return EXIT_RUNTIME
        print(f"vprloc: error: {known[0]}", file=sys.stderr)
        return known[1]


if __name__ == "__main__":
    sys.exit(main())
