"""The ``vprloc`` command line.

``vprloc eval`` trains or builds each method on a reference traversal, scores a query traversal and
prints the field's metrics side by side (see :mod:`service.vpr.evaluation`). Every error a user can
cause (a missing folder, an unreadable image, an unknown method, a ground truth of the wrong length)
ends with one line ``vprloc: error: ...`` and exit status 2.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Sequence

EXIT_USAGE = 2


class CLIError(Exception):
    """A user error: printed as one line, exit status 2."""


class Reporter:
    """Progress lines on stderr, at most a few per second per source."""

    def __init__(self, quiet: bool = False) -> None:
        self.quiet = quiet
        self.t0 = time.monotonic()
        self._last: dict[str, float] = {}

    def __call__(self, message: str) -> None:
        if self.quiet:
            return
        key = message.split(":", 1)[0]
        now = time.monotonic()
        if " epoch " in f" {message} " and now - self._last.get(key, 0.0) < 1.0:
            return  # training epochs: at most one line a second per technique
        self._last[key] = now
        print(f"[{now - self.t0:7.1f}s] {message}", file=sys.stderr, flush=True)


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


def _print_table(results: dict, out=sys.stdout) -> None:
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
        raise CLIError("with --http the map is the reference: --reference, --precomputed, --synthetic and --slice do not apply")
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
        job = api.wait_job(submitted["job"]["id"], progress=say)
        if job["status"] != "succeeded":
            raise CLIError(f"evaluation job {job['id']} {job['status']}: {job['error']}")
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
            raise CLIError(str(exc)) from None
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
        print(json.dumps(info))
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
    if settings.http:
        with _api_client(settings) as api:
            job = api.train_map(args.name, args.version, techniques)
            print(f"training job {job['id']} queued")
            if args.wait:
                job = api.wait_job(job["id"], progress=Reporter(args.quiet))
                print(f"training job {job['id']}: {job['status']}")
                return 0 if job["status"] == "succeeded" else 1
        return 0
    from .store import ModelsStore

    store = ModelsStore(settings.data_dir)
    say = Reporter(args.quiet)
    version = args.version or store.versions(args.name)[-1].version
    info = store.train_version(args.name, version, techniques=techniques, seed=args.seed,
                               progress=lambda frac, stage, msg: say(f"{stage}: {msg} ({frac:.0%})"))
    print(f"map {info.map} version {info.version}: {info.status} ({', '.join(techniques)})")
    return 0


def cmd_worker(args) -> int:
    """Run the job executor on its own (another machine sharing the database and models store)."""
    import logging
    import signal

    from .db.engine import migrate
    from .jobs import make_executor

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    settings = _settings(args)
    Path(settings.data_dir).mkdir(parents=True, exist_ok=True)
    if settings.database_url is None:
        migrate(settings.resolved_database_url)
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
            for move in getattr(session, "failovers", ()):
                say(f"frame {move['seq']}: {move['from']} failed; resumed on {move['to']} after "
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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vprloc", description="Visual place recognition localization service")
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
                         "precomputed names, sic(t), seqslam(t), music(t1,t2), a_music(t1,t2[;budget_ms=X]), mpf(t1,t2)")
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
    kc.add_argument("--scope", required=True, choices=["robot", "operator", "admin"])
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

    maps = sub.add_parser("map", help="maps: create from a reference traversal, train").add_subparsers(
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
    mt.add_argument("--wait", action="store_true", help="with --http: wait for the job to finish")
    server_flags(mt, ports=False)
    client_flags(mt)
    mt.set_defaults(func=cmd_map_train)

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


def _known_error(exc: Exception) -> str | None:
    """One-line text for errors a user can cause (store and gRPC errors), None for bugs."""
    import grpc

    if isinstance(exc, grpc.RpcError) and hasattr(exc, "code"):
        return f"{exc.code().name}: {exc.details()}"
    from .http_client import ApiError

    if isinstance(exc, ApiError):
        return str(exc)
    import httpx

    if isinstance(exc, httpx.TransportError):  # unreachable, refused, or a TLS handshake that failed
        where = f" {exc.request.url.scheme}://{exc.request.url.netloc.decode()}" if _has_request(exc) else ""
        return f"cannot talk to the HTTP API{where}: {str(exc) or type(exc).__name__}"
    from .startup import StartupError

    if isinstance(exc, StartupError):  # a server started by another verb (demo): a taken port, a bad TLS file
        return str(exc)
    try:
        from .store import StoreError
    except ImportError:
        return None
    return str(exc) if isinstance(exc, StoreError) else None


def _has_request(exc) -> bool:
    try:
        exc.request
    except RuntimeError:  # httpx raises when the error carries no request
        return False
    return True


def main(argv: Sequence[str] | None = None) -> int:
    import torch

    # Inference parallelises over queries and frames in our own threads; torch's intra-op pool only adds
    # wake-up latency on small ops (training raises it for its large GEMMs). See techniques/droso.py.
    torch.set_num_threads(1)
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "command", None) == "eval" and args.tolerance is None and args.ground_truth is None:
        if args.synthetic or args.http or args.map:
            # synthetic routes are aligned; an evaluation job defaults to tolerance 1 on the server
            args.tolerance = 1
        else:
            parser.error("eval needs --tolerance K or --ground-truth FILE")
    try:
        return args.func(args)
    except CLIError as exc:
        print(f"vprloc: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (ValueError, FileNotFoundError, NotADirectoryError, PermissionError, FileExistsError) as exc:
        print(f"vprloc: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except Exception as exc:
        message = _known_error(exc)
        if message is None:
            raise
        print(f"vprloc: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("vprloc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
