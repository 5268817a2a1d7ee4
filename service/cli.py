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


def _ground_truth(args, n_queries: int, n_references: int, poses=None):
    from .vpr.metrics import GroundTruth

    if getattr(args, "radius_m", None) is not None or (poses is not None and args.tolerance is None
                                                        and not args.ground_truth):
        from .vpr.position_error import GROUND_TRUTH_RADIUS_M, ground_truth_from_poses

        if poses is None:
            raise CLIError("--radius-m needs the poses of both traversals (--pose-topic, or --poses and "
                           "--query-poses beside folders)")
        gt = ground_truth_from_poses(poses[0], poses[1], args.radius_m or GROUND_TRUTH_RADIUS_M)
    elif args.tolerance is None and not args.ground_truth:
        raise CLIError("eval needs --tolerance K or --ground-truth FILE when the traversals have no poses")
    elif args.ground_truth:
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
    if any(res.get("position_error_median_m") is not None for res in results.values()):
        from .cli_recordings import POSITION_COLUMNS

        cols[4:4] = list(POSITION_COLUMNS)  # the metres beside R@1 and the AUCs
    rows = []
    for name, res in results.items():
        row = [name]
        for _, key in cols[1:]:
            v = res.get(key)
            if key == "position_error_median_m":
                row.append(_metres(v).removesuffix(" m"))
                continue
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
        references, queries, dataset, poses = _load_traversals(args, say)
        gt = _ground_truth(args, len(queries), len(references), poses)
        if poses is not None:
            dataset["ground_truth"] = _gt_label(args)
        results, _ = evaluation.run_live(methods, references, queries, gt, seed=args.seed, progress=say,
                                         reference_poses=None if poses is None else poses[0],
                                         query_poses=None if poses is None else poses[1])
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
    from . import cli_recordings as rec

    recording = rec.check_flags(args.query, "--query", args.query_image_topic or args.image_topic,
                                args.query_pose_topic or args.pose_topic, args.every, args.query_poses)
    if args.poses or args.query_poses:
        raise CLIError("--poses and --query-poses do not apply with --http: the map's places carry their own "
                       "poses, and the queries' come from a recording's --pose-topic")
    with _api_client(settings) as api:
        if recording:
            say(f"uploading the recording {args.query}")
            submitted = api.evaluate(args.map, methods, recording=rec.upload_parts(args.query),
                                     image_topic=args.query_image_topic or args.image_topic,
                                     pose_topic=args.query_pose_topic or args.pose_topic, every=args.every,
                                     version=args.map_version, tolerance=args.tolerance, ground_truth=ground_truth,
                                     ground_truth_radius_m=args.radius_m, seed=args.seed)
        elif args.query_on_server:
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


def _gt_label(args) -> str:
    from .vpr.position_error import GROUND_TRUTH_RADIUS_M

    if args.ground_truth:
        return f"file {args.ground_truth}"
    if args.tolerance is not None:
        return f"aligned +-{args.tolerance}"
    return f"places within {args.radius_m or GROUND_TRUTH_RADIUS_M:g} m of the query's pose"


def _load_traversals(args, say):
    from .vpr.datasets import read_traversal, synthetic_route

    if args.synthetic:
        if args.reference or args.query:
            raise CLIError("--synthetic excludes --reference and --query")
        say(f"synthetic route: {args.synthetic} places, seed {args.seed}")
        references, queries = synthetic_route(args.synthetic, seed=args.seed)
        return references, queries, {"synthetic": args.synthetic}, None
    if not (args.reference and args.query):
        raise CLIError("give --reference DIR and --query DIR (or --precomputed DIR, or --synthetic N)")
    from . import cli_recordings as rec

    recorded = [rec.is_recording(p) for p in (args.reference, args.query)]
    topic_flags = (args.image_topic, args.pose_topic, args.every, args.query_image_topic, args.query_pose_topic)
    if any(recorded) or any(topic_flags) or args.poses or args.query_poses:
        if args.slice:
            raise CLIError("--slice applies to two folders of images; subsample a recording with --every")
        settings = _settings(args)
        say(f"reading {args.reference} and {args.query}")
        ref = rec.load(args.reference, "--reference", settings, args.image_topic, args.pose_topic, args.every,
                       args.poses, say=say)
        qry = rec.load(args.query, "--query", settings, args.query_image_topic or args.image_topic,
                       args.query_pose_topic or args.pose_topic, args.every, args.query_poses, say=say)
        for t in (ref, qry):
            say.line(t.describe())
        if (ref.poses is None) != (qry.poses is None):
            which = "reference" if ref.poses is None else "query"
            print(f"vprloc eval: the {which} has no poses: no position error (give both a pose topic)",
                  file=sys.stderr)
        poses = (ref.poses, qry.poses) if ref.poses is not None and qry.poses is not None else None
        from .vpr.images import EncodedImages

        dataset = {"reference": ref.source, "query": qry.source, "n_references": len(ref.images),
                   "n_queries": len(qry.images)}
        return EncodedImages(ref.images), EncodedImages(qry.images), dataset, poses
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
    return references, queries, dataset, None


# -- service verbs -----------------------------------------------------------------------------
def _settings(args):
    from .config import load_settings

    explicit = dict(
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
    )
    return load_settings(**{**_generated_settings(args, skip=set(explicit)), **explicit})


def _generated_settings(args, skip: set[str]) -> dict:
    """The values of the flags :func:`settings_flags` made (`vprloc serve`): one per Settings field not
    in ``skip`` (those _settings() maps by hand, some from flags of other names)."""
    from .config import Settings

    names = set(Settings.model_fields) - _NOT_SERVE_FLAGS - skip
    return {name: getattr(args, name) for name in names if getattr(args, name, None) is not None}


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
    from . import cli_recordings as rec

    settings = _settings(args)
    names = None
    if args.place_names:
        names = [line.strip() for line in Path(args.place_names).read_text().splitlines() if line.strip()]
    if settings.http:
        recording = rec.check_flags(args.reference, "--reference", args.image_topic, args.pose_topic, args.every,
                                    args.poses)
        with _api_client(settings) as api:
            if recording:
                info = api.create_map(args.name, recording=rec.upload_parts(args.reference),
                                      image_topic=args.image_topic, pose_topic=args.pose_topic, every=args.every,
                                      place_names=names)
            else:
                info = api.create_map(args.name, _read_upload(args.reference), place_names=names,
                                      poses_csv=rec.poses_csv_part(args.poses))
        print(f"map {info['map']} version {info['version']}: {info['n_places']} places, status {info['status']}"
              f"{_poses_note(info)}")
        return 0
    from .store import ModelsStore

    say = Reporter(args.quiet)
    ref = rec.load(args.reference, "--reference", settings, args.image_topic, args.pose_topic, args.every,
                   args.poses, say=say)
    if ref.source.get("format"):
        say.line(ref.describe())
    _require_migrated(settings)
    info = ModelsStore(settings.data_dir).create_version(args.name, ref.images, place_names=names or ref.names,
                                                         description=ref.description, poses=ref.poses)
    print(f"map {info.map} version {info.version}: {info.n_places} places, status {info.status}"
          f"{_poses_note({'poses': info.poses})}")
    return 0


def _poses_note(version: dict) -> str:
    """``, places with poses (xyz in map)`` for a version whose places have poses, else ``""``."""
    poses = version.get("poses")
    if not poses:
        return ""
    where = f" in {poses['frame_id']}" if poses.get("frame_id") and poses.get("kind") == "xyz" else ""
    return f", places with poses ({poses['kind']}{where})"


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
                params: dict | None = None, done=None) -> int:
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
    print(done(result, job.id) if done is not None else
          f"map {result.map} version {result.version}: {result.status} ({', '.join(techniques)}); job {job.id}")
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
        from .http_client import job_line

        say(job_line(job), job["progress"])

    try:
        return api.wait_job(job_id, on_change=show, poll_s=poll_s)
    finally:
        say.close()


# -- managing what was made: maps and jobs -----------------------------------------------------------
class RuntimeFailure(Exception):
    """An expected failure that is not a usage error (a refused delete, a failed job): one line, exit 1."""


def _require_migrated(settings) -> None:
    """A ``--database-url`` (or VPRLOC_DATABASE_URL) is not migrated by the local verbs: it must be at head."""
    if settings.database_url is not None:
        from .db.engine import schema_behind

        behind = schema_behind(settings.database_url)
        if behind:
            raise RuntimeFailure(f"{behind}: {_MIGRATE_HINT}")


class _Local:
    """The management verbs on the data directory and its database directly (no server).

    The embedded SQLite default migrates itself; a ``--database-url`` must be migrated already
    (``vprloc migrate``). Running servers publish their live sessions to the database
    (:mod:`service.db.live`): deleting a version a robot is on is refused here as through ``--http``.
    """

    def __init__(self, settings) -> None:
        from .store import ModelsStore

        self.settings = settings
        data_dir = Path(settings.data_dir)
        if not data_dir.is_dir():  # a typo'd --data-dir: say so instead of making that folder
            raise CLIError(f"no data directory at {data_dir.resolve()}: give the real one with --data-dir DIR "
                           "(VPRLOC_DATA_DIR; default ./models_store), or make a new one with "
                           f"`vprloc map create NAME --reference DIR --data-dir {settings.data_dir}`")
        _require_migrated(settings)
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

    def _robots_on(self, map_name: str, version: int) -> list[str]:
        from .db import live

        return live.robots_on(self.db, map_name, version)  # what every running server published

    def _ttl(self, map_name: str) -> float:
        """The session TTL of the servers holding the map (what a refusal names), else this one's."""
        from .db import live

        return live.session_ttl(self.db, map_name) or self.settings.session_ttl_s

    def delete_map(self, name: str) -> None:
        from .jobs import manage

        manage.delete_map(self.store, self.db, name, sessions_on=self._robots_on, ttl_s=self._ttl(name))

    def delete_version(self, name: str, version: int) -> None:
        from .jobs import manage

        manage.delete_version(self.store, self.db, name, version, sessions_on=self._robots_on, ttl_s=self._ttl(name))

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
        rows.append((f"v{v['version']}", v["status"], str(v["n_places"]), _poses_cell(v), _when(v["created_at"]),
                     _size(size), techniques + (f" ({v['error']})" if v.get("error") else "")))
    _table(("VERSION", "STATUS", "PLACES", "POSES", "CREATED", "MODELS", "TECHNIQUES (fit time)"), rows,
           "(no versions)")
    return 0


def _poses_cell(version: dict) -> str:
    """``map show``'s POSES column: ``xyz (map)``, ``geo``, or ``none``."""
    poses = version.get("poses") if version.get("has_poses") else None
    if not poses:
        return "none"
    return poses["kind"] + (f" ({poses['frame_id']})" if poses.get("frame_id") and poses["kind"] == "xyz" else "")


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
    from .http_client import stage_text

    print(f"  stage:    {stage_text(j['stage'], j['message']) or '-'}")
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
    from . import cli_recordings as rec

    settings = _settings(args)
    if settings.http:  # upload the new places as a version extending the base, then train it like the base
        recording = rec.check_flags(args.reference, "--reference", args.image_topic, args.pose_topic, args.every,
                                    args.poses)
        with _api_client(settings) as api:
            versions = api.get_map(args.name)["versions"]
            ready = [v for v in versions if v["status"] == "ready"]
            base = next((v for v in versions if v["version"] == args.base_version), None) if args.base_version \
                else (ready[-1] if ready else None)
            if base is None or base["status"] != "ready":
                which = f"v{args.base_version} is not a ready version" if args.base_version else "no ready version"
                raise CLIError(f"map {args.name}: {which} to extend")
            if recording:
                created = api.create_map(args.name, extends=base["version"], recording=rec.upload_parts(args.reference),
                                         image_topic=args.image_topic, pose_topic=args.pose_topic, every=args.every)
            else:
                created = api.create_map(args.name, _read_upload(args.reference), extends=base["version"],
                                         poses_csv=rec.poses_csv_part(args.poses))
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
    # here: the new version, then its training as a job of this process, as `map train` does (every
    # training is a job: `vprloc jobs list` shows it, `vprloc jobs cancel` stops it between epochs)
    say = Reporter(args.quiet)
    new = rec.load(args.reference, "--reference", settings, args.image_topic, args.pose_topic, args.every,
                   args.poses, say=say)
    if new.source.get("format"):
        say.line(new.describe())
    t0 = time.perf_counter()
    local = _Local(settings)
    try:
        store = local.store
        base = _extend_base(store, args.name, args.base_version)
        created = store.create_version(args.name, new.images, place_names=new.names, extends=base.version,
                                       poses=new.poses)
        params = {n: {k: v for k, v in r.params.items() if k != "indices_sha"} for n, r in base.techniques.items()}
        return _train_here(local, args.name, created.version, tuple(base.techniques), 0, say, params,
                           done=lambda info, job_id: f"map {info.map} version {info.version}: {info.status}, "
                           f"{info.n_places} places ({info.description}) in {time.perf_counter() - t0:.1f} s; "
                           f"job {job_id}")
    finally:
        local.close()


def _extend_base(store, name: str, base_version: int | None):
    """The ready version a local `map extend` grows (default: the newest ready one)."""
    from .store import VersionNotReady

    if base_version is None:
        ready = [v for v in store.versions(name) if v.ready]
        if not ready:
            raise VersionNotReady(f"map '{name}' has no ready version to extend")
        return ready[-1]
    base = store.version_info(name, base_version)
    if not base.ready:
        raise VersionNotReady(f"map '{name}' v{base_version} is {base.status}, not a ready version to extend")
    return base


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
    from contextlib import nullcontext

    from . import cli_recordings as rec

    settings = _settings(args)
    frames_in, total, what = rec.query_frames(args.query, settings, args.image_topic, args.pose_topic, args.every)
    if args.mcap and not str(args.mcap).endswith(".mcap"):
        raise CLIError(f"--mcap {args.mcap}: name the run's file *.mcap")
    say = Reporter(args.quiet)
    pacer = rec.Pacer(args.rate)
    frames: list[dict] = []
    query_poses: list[dict | None] = []
    options = {}
    if args.techniques:
        options["techniques"] = _technique_list(args.techniques, settings)
    if args.budget_ms:
        options["latency_budget_ms"] = args.budget_ms
    if args.method:
        options["method"] = args.method
    of = f"/{total}" if total else ""
    with _grpc_client(settings) as client:
        with client.session(args.robot_id, args.map, reset=not args.resume, **options) as session:
            version = session.info["map_version"]
            say(f"session {session.info['session_id']} on {args.map} v{version} "
                f"({session.info['n_places']} places, techniques {', '.join(session.info['techniques'])}); "
                f"streaming {what}" + (" at the recorded rate" if pacer.recorded else ""))
            run = None
            if args.mcap:
                from .recordings import RunWriter

                run = RunWriter(args.mcap, args.map, version)
            with run if run is not None else nullcontext():
                for i, frame in enumerate(frames_in):
                    pacer.wait(frame.stamp_ns)
                    answer = session.localize(frame.data)
                    answer.setdefault("pose", None)  # every answer has the key; a frame's error answer matched no place
                    if frame.stamp_ns is not None:
                        answer["stamp_ns"] = frame.stamp_ns
                    if frame.pose is not None:
                        answer["query_pose"] = frame.pose
                    frames.append(answer)
                    query_poses.append(frame.pose)
                    if run is not None:
                        run.write(frame.stamp_ns if frame.stamp_ns is not None else time.time_ns(), frame.data,
                                  answer, frame.pose)
                    if "error" in answer:
                        say(f"frame {answer['seq']}: {answer['error']}: {answer['message']}")
                    elif i % 25 == 0 or (total and i == total - 1):
                        say(f"frame {i + 1}{of}: place {answer['place_index']} ({answer['technique']}, "
                            f"{answer['latency_ms']:.1f} ms)" + (f", at {rec.pose_text(answer['pose'])}"
                                                                  if answer.get("pose") else ""))
            for move in getattr(session, "failovers", ()):  # every one, never throttled away
                say.line(f"frame {move['seq']}: {move['from']} failed; resumed on {move['to']} after "
                         f"{move['seconds']:.1f} s ({move['frames']} frames kept)")
    say.close()
    errors = rec.localize_errors(frames, query_poses)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        doc: dict = {"frames": frames}
        if errors is not None:
            doc["position_error"] = errors
        Path(args.json).write_text(json.dumps(doc, indent=1))
    answered = [f for f in frames if "error" not in f]
    print(f"{len(answered)}/{len(frames)} frames answered" + (f"; written to {args.mcap}" if args.mcap else ""))
    if answered and answered[-1].get("pose") is not None:
        print(f"last answer: place {answered[-1]['place_index']} at {rec.pose_text(answered[-1]['pose'])}")
    if errors is not None:
        print(f"position error over {errors['frames']} frames with poses: median "
              f"{_metres(errors['position_error_median_m'])}, within 5 m {errors['within_5m']:.3f}, "
              f"10 m {errors['within_10m']:.3f}, 25 m {errors['within_25m']:.3f}")
    if args.tolerance is not None or args.ground_truth:
        from .vpr.metrics import GroundTruth

        matches = [f.get("place_index", -1) for f in frames]
        n_ref = max(max(matches) + 1, len(frames))
        gt = (GroundTruth.from_json(args.ground_truth) if args.ground_truth
              else GroundTruth.from_tolerance(len(frames), n_ref, args.tolerance))
        correct = sum(gt.is_correct(q, m) for q, m in enumerate(matches) if m >= 0)
        print(f"R@1 {correct / len(frames):.3f}")
    return 0


def _metres(value) -> str:
    import math

    return "-" if value is None else ("inf" if math.isinf(value) else f"{value:.1f} m")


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


#: The arguments being parsed (main sets it): a usage error can name the one that confused argparse.
_ARGV: list[str] = []


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line, pointing at the verb's ``--help`` (not argparse's usage block)."""

    def error(self, message: str):
        hint = ""
        if "the following arguments are required" in message:
            dashed = [a for a in _ARGV if a.startswith("-") and a != "--" and a.split("=")[0] not in
                      self._option_string_actions]
            if dashed:  # `keys revoke -QsxKvsT`: a value that starts with '-' reads as an unknown flag
                shown = " ".join(a for a in _ARGV if a not in dashed)
                hint = (f"; '{dashed[0]}' starts with '-', so it reads as a flag: put `--` before it, e.g. "
                        f"`vprloc {shown} -- {dashed[0]}`")
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}{hint} (see {self.prog} --help)\n")


#: Settings fields of the client verbs (not flags of `vprloc serve`), and those serve spells otherwise.
_NOT_SERVE_FLAGS = {"grpc", "http", "api_key", "tls_ca", "tls_client_cert", "tls_client_key", "auth",
                    "dataset_roots",
                    "session_store_secret"}  # environment only: a secret on the command line shows in `ps`


def settings_flags(parser: argparse.ArgumentParser) -> None:
    """A flag ``--<field>`` for every :class:`service.config.Settings` field the parser does not have yet,
    generated from the field (its type, its description, ``VPRLOC_<FIELD>`` and its default), so that
    every setting of the server is a flag of `vprloc serve` (tests/cli/test_cli_flags.py checks it)."""
    from .config import Settings

    group = parser.add_argument_group("every other setting (each also VPRLOC_<NAME>)")
    for name, field in Settings.model_fields.items():
        flag = "--" + name.replace("_", "-")
        if name in _NOT_SERVE_FLAGS or flag in parser._option_string_actions:
            continue
        kind, shown = _flag_kind(field.annotation), _shown_default(field)
        help_text = f"{field.description or name.replace('_', ' ')} (VPRLOC_{name.upper()}; default {shown})"
        if kind is bool:
            group.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        elif kind is tuple:
            group.add_argument(flag, dest=name, metavar="A,B", type=_comma_list, help=help_text)
        else:
            unit = name.rsplit("_", 1)[-1]
            group.add_argument(flag, dest=name, type=kind, metavar=unit.upper() if unit in ("s", "ms") else "N"
                               if kind is int else "VALUE", help=help_text)


def _flag_kind(annotation):
    """bool, int, float, tuple (comma-separated) or str for a Settings annotation."""
    import typing

    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    origin = typing.get_origin(annotation)
    if origin is typing.Annotated:
        return _flag_kind(args[0])
    if origin is tuple:
        return tuple
    if args and origin is not None and origin is not tuple:  # X | None
        return _flag_kind(args[0])
    return annotation if annotation in (bool, int, float) else str


def _shown_default(field) -> str:
    if field.default_factory is not None:
        return "by the machine"
    value = field.default
    if value is None or value == ():
        return "none"
    if isinstance(value, tuple):
        return ",".join(map(str, value))
    return f"{value:g}" if isinstance(value, float) else str(value)


def _comma_list(text: str) -> tuple[str, ...]:
    return tuple(part.strip() for part in text.split(",") if part.strip())


def rec_flags(p, what: str, query: bool = False, poses_csv: bool = True) -> None:
    """The flags of a reference or query that is a robot recording (:mod:`service.cli_recordings`)."""
    g = p.add_argument_group("recordings (a ROS 1 .bag, a ROS 2 bag folder or .db3, an .mcap with ROS 2 "
                             "CDR messages)")
    g.add_argument("--image-topic", metavar="T", help=f"the camera topic of {what} (sensor_msgs/Image or "
                                                      "CompressedImage)")
    g.add_argument("--pose-topic", metavar="P", help="its poses (nav_msgs/Odometry, geometry_msgs/PoseStamped, "
                                                     "PoseWithCovarianceStamped, sensor_msgs/NavSatFix), "
                                                     "interpolated at each image's time stamp")
    g.add_argument("--every", metavar="SPACING", help="keep a frame every SPACING: 0.5s, 500ms (time) or 2m "
                                                      "(distance, needs --pose-topic); default every frame")
    if query:
        g.add_argument("--query-image-topic", metavar="T", help="the query's camera topic when it differs")
        g.add_argument("--query-pose-topic", metavar="P", help="the query's pose topic when it differs")
    if poses_csv:
        g.add_argument("--poses", metavar="CSV", help="beside a folder of images: one pose per image (columns x, "
                                                      "y[, z][, qx, qy, qz, qw | yaw][, frame_id][, image], or "
                                                      "latitude, longitude[, altitude])")
    if query and poses_csv:
        g.add_argument("--query-poses", metavar="CSV", help="beside the query folder: one pose per query image")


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
    gt.add_argument("--radius-m", type=_positive_float, metavar="M",
                    help="with poses: the correct places of a query are those within M metres of its pose "
                         "(the default when both traversals have poses: 25)")
    rec_flags(ev, "both traversals", query=True)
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
    settings_flags(sv)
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
    mc.add_argument("--reference", required=True, help="folder of reference images (route order = filename order), "
                                                        "or a recording (with --image-topic)")
    mc.add_argument("--place-names", help="text file, one place name per line (default: the file names; for a "
                                          "recording, the message index and time)")
    rec_flags(mc, "the recording")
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
                    help="folder of the new places' images (route order = filename order), or a recording "
                         "(with --image-topic)")
    me.add_argument("--base-version", type=_positive_int, help="default: the newest ready version")
    rec_flags(me, "the recording")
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
    lo.add_argument("--query", required=True, help="folder of frames (filename order), or a recording (with "
                                                    "--image-topic)")
    lo.add_argument("--json", metavar="OUT", help="write the per-frame answers (each with the matched place's "
                                                  "'pose')")
    rec_flags(lo, "the recording", poses_csv=False)
    lo.add_argument("--rate", choices=["recorded", "fast"], default="recorded",
                    help="a recording's frames at the rate they were recorded (default), or each as soon as the "
                         "previous one is answered")
    lo.add_argument("--mcap", metavar="RUN", help="write the run as MCAP with Foxglove's schemas (query images, "
                                                  "matched poses, estimated position, answers)")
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
        elif code == grpc.StatusCode.UNAVAILABLE:
            text += f" ({_grpc_unavailable_hint(exc.details() or '')})"
        return text, EXIT_USAGE if code == grpc.StatusCode.INVALID_ARGUMENT else EXIT_RUNTIME
    from .http_client import ApiError

    if isinstance(exc, ApiError):
        text = str(exc) + (f" ({_KEY_HINT})" if exc.status == 401 else "")
        return text, EXIT_USAGE if exc.status in (400, 413, 422) else EXIT_RUNTIME  # 413: the input is too large
    import httpx

    if isinstance(exc, httpx.TransportError):  # unreachable, refused, or a TLS handshake that failed
        where = f" {exc.request.url.scheme}://{exc.request.url.netloc.decode()}" if _has_request(exc) else ""
        text = f"cannot talk to the HTTP API{where}: {str(exc) or type(exc).__name__}"
        return text + _http_transport_hint(exc, where), EXIT_RUNTIME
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


def _grpc_unavailable_hint(details: str) -> str:
    """What to do about a gRPC UNAVAILABLE: most often a plaintext client at a TLS server or back."""
    lowered = details.lower()
    if "socket closed" in lowered or "connection reset" in lowered or "end of file" in lowered:
        return ("the server closed the connection: if it serves TLS, give its CA with --tls-ca FILE "
                "(VPRLOC_TLS_CA)")
    if "ssl" in lowered or "handshake" in lowered or "certificate" in lowered:
        return ("the TLS handshake failed: check --tls-ca FILE is the CA that signed the server's certificate, "
                "that the certificate names this host, or that the server serves TLS at all")
    return "is `vprloc serve` running at that --grpc address (VPRLOC_GRPC)?"


def _http_transport_hint(exc, where: str) -> str:
    """What to do about an HTTP transport failure: http:// to a TLS server, an unverified certificate."""
    import httpx

    text = str(exc).lower()
    if "certificate verify failed" in text or "certificate_verify_failed" in text:
        return (" (the server's certificate is not signed by a CA this client trusts: give that CA with "
                "--tls-ca FILE, VPRLOC_TLS_CA; the certificate must name the host in the URL)")
    if where.startswith(" http://") and isinstance(exc, (httpx.RemoteProtocolError, httpx.ReadError)):
        return f" (if the server serves TLS, use https://{where[len(' http://'):]} with --tls-ca FILE)"
    if "wrong version number" in text or "record layer" in text:
        return " (the server does not serve TLS there: use http://)"
    if isinstance(exc, httpx.ConnectError):
        return " (is `vprloc serve` running at that --http URL, VPRLOC_HTTP?)"
    return ""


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


def _leaf_parser(parser: argparse.ArgumentParser, args) -> argparse.ArgumentParser:
    """The parser of the verb ``args`` were parsed for (``vprloc map delete``'s, not ``vprloc``'s)."""
    while True:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        name = getattr(args, subs[0].dest, None) if subs else None
        if not subs or name not in subs[0].choices:
            return parser
        parser = subs[0].choices[name]


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    _ARGV[:] = list(sys.argv[1:] if argv is None else argv)
    args, unknown = parser.parse_known_args(argv)
    if unknown:  # named by the verb they were given to, with its --help (not the top-level one)
        _leaf_parser(parser, args).error(f"unrecognized arguments: {' '.join(unknown)}")
    if getattr(args, "command", None) == "eval" and args.tolerance is None and args.ground_truth is None \
            and args.radius_m is None and not (args.pose_topic or args.query_pose_topic or args.query_poses):
        if args.synthetic or args.http or args.map:
            # synthetic routes are aligned; an evaluation job defaults to tolerance 1 on the server
            args.tolerance = 1
        else:
            parser.error("eval needs --tolerance K or --ground-truth FILE (or the poses of both traversals: "
                         "--pose-topic P, --radius-m M)")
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
