"""``vprloc eval``: methods side by side on a reference and a query traversal.

Each method is trained or built on the reference traversal and scored on the query traversal
(:mod:`service.vpr.evaluation`): a table of the field's metrics, optionally JSON and plots. The
traversals are two folders of images, two recordings, precomputed similarity matrices or a
synthetic route; with ``--http`` and ``--map`` the reference is a stored map and the evaluation is a
job on the server.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from . import recordings as rec
from .failures import CLIError, RuntimeFailure
from .output import Reporter, metres, table, write_json
from .parsing import LaterText, non_negative_int, place_slice, positive
from .remote import api_client, dashboard_url, follow_job, read_upload
from .settings import CLIENT_TLS, flags, settings_from


def methods_help() -> str:
    """What ``--methods`` takes, from the technique registry and the method grammar."""
    from ..vpr.sequence.spec import KINDS, ONE_TECHNIQUE_KINDS
    from ..vpr.techniques import TECHNIQUE_NAMES

    kinds = ", ".join(f"{k}(t)" if k in ONE_TECHNIQUE_KINDS else f"{k}(t1,t2)" for k in KINDS)
    return (f"comma-separated: {', '.join(TECHNIQUE_NAMES)}, precomputed names, {kinds}; options after ';', "
            "e.g. a_music(t1,t2;budget_ms=X)").replace("%", "%%")


def register(sub) -> None:
    ev = sub.add_parser("eval", help="evaluate VPR methods side by side on a reference/query pair")
    src = ev.add_argument_group("data (one of)")
    src.add_argument("--reference", help="folder of reference images (route order = filename order)")
    src.add_argument("--query", help="folder of query images (filename order)")
    src.add_argument("--precomputed", help="folder of <Technique>.npy similarity matrices (queries x references)")
    src.add_argument("--synthetic", type=non_negative_int, metavar="N",
                     help="a synthetic demo route of N places (two traversals generated from --seed)")
    gt = ev.add_mutually_exclusive_group()
    gt.add_argument("--tolerance", type=non_negative_int, metavar="K",
                    help="aligned traversals: query q matches references q-K..q+K")
    gt.add_argument("--ground-truth", metavar="FILE", help='JSON {"query_to_reference": [[...], ...]}')
    gt.add_argument("--radius-m", type=positive, metavar="M",
                    help="with poses: the correct places of a query are those within M metres of its pose "
                         "(the default when both traversals have poses: 25)")
    rec.flags(ev, "both traversals", query=True)
    ev.add_argument("--methods", required=True, help=LaterText(methods_help))
    ev.add_argument("--slice", type=place_slice, metavar="START:END",
                    help="use places START..END-1 of both traversals (e.g. Nordland's dev block 1000:2000)")
    ev.add_argument("--seed", type=non_negative_int, default=0, help="seed of the trained techniques (default 0)")
    ev.add_argument("--json", metavar="OUT", help="write the results as JSON")
    ev.add_argument("--plot", metavar="PNG", help="write the PR curves of all methods")
    ev.add_argument("--plot-selection", metavar="PNG", help="write the technique chosen per frame (MuSIC/A-MuSIC)")
    ev.add_argument("--quiet", action="store_true", help="no progress on stderr")
    api = ev.add_argument_group("through the HTTP API (an evaluation job against a stored map)")
    flags(api, "http", "api_key", *CLIENT_TLS, help={
        "http": "HTTP API base URL: submit an evaluation job instead",
        "api_key": "API key, operator scope (admin for --query-on-server)"})
    api.add_argument("--map", help="the map to evaluate against (its references and trained models)")
    api.add_argument("--map-version", type=non_negative_int, help="default: the newest version")
    api.add_argument("--query-on-server", action="store_true",
                     help="--query names a folder on the server instead of one to upload (admin key)")
    ev.set_defaults(func=run, check=check_ground_truth_flags, computes=True)


def check_ground_truth_flags(parser, args) -> None:
    """Before anything runs: a ground truth is given, or the traversals' poses make one."""
    if args.tolerance is None and args.ground_truth is None and args.radius_m is None \
            and not (args.pose_topic or args.query_pose_topic or args.query_poses):
        if args.synthetic or args.http or args.map:
            # synthetic routes are aligned; an evaluation job defaults to tolerance 1 on the server
            args.tolerance = 1
        else:
            parser.error("eval needs --tolerance K or --ground-truth FILE (or the poses of both traversals: "
                         "--pose-topic P, --radius-m M)")


def run(args) -> int:
    from ..vpr import evaluation
    from ..vpr.sequence.spec import parse as parse_method
    from ..vpr.sequence.spec import split_methods

    try:
        methods = split_methods(args.methods)
        for m in methods:
            parse_method(m)
    except ValueError as exc:
        raise CLIError(f"--methods: {exc}") from exc
    say = Reporter(args.quiet)
    if args.http or args.map:
        return _over_http(args, methods, say)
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
    print_results({name: res.to_dict(per_query=False) for name, res in results.items()})
    if args.json:
        write_json(args.json, {"dataset": dataset, "seed": args.seed,
                               "methods": {name: res.to_dict(per_query=True) for name, res in results.items()}})
        say(f"wrote {args.json}")
    if args.plot:
        from ..plots import plot_pr_curves

        plot_pr_curves(results, gt, args.plot)
        say(f"wrote {args.plot}")
    if args.plot_selection:
        from ..plots import plot_selection

        if not plot_selection(results, args.plot_selection):
            raise CLIError("--plot-selection needs at least one music/a_music method in --methods")
        say(f"wrote {args.plot_selection}")
    return 0


def print_results(results: dict, out=None) -> None:
    """The metrics of each method, a row per method (the position error beside R@1 when there is one)."""
    cols = [("method", None), ("R@1", "recall_at_1"), ("R@5", "recall_at_5"), ("R@10", "recall_at_10"),
            ("AUC(VPR-Bench)", "auc_vprbench"), ("AUC(std)", "auc"), ("EP", "ep"), ("R@100P", "r_at_100p"),
            ("ms/query", "ms_per_query"), ("fit s", "fit_seconds"), ("runs", "technique_runs")]
    if any(res.get("position_error_median_m") is not None for res in results.values()):
        cols[4:4] = list(rec.POSITION_COLUMNS)  # the metres beside R@1 and the AUCs
    rows = []
    for name, res in results.items():
        row = [name]
        for _, key in cols[1:]:
            v = res.get(key)
            if key == "position_error_median_m":
                row.append(metres(v).removesuffix(" m"))
                continue
            row.append("-" if v is None else (f"{v:d}" if isinstance(v, int) else f"{v:.3f}"))
        rows.append(row)
    table([c[0] for c in cols], rows, out=out or sys.stdout)


def _over_http(args, methods: list[str], say) -> int:
    """``vprloc eval --http URL --map NAME --query DIR``: an evaluation job on the server."""
    settings = settings_from(args)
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
    recording = rec.check_flags(args.query, "--query", args.query_image_topic or args.image_topic,
                                args.query_pose_topic or args.pose_topic, args.every, args.query_poses)
    if args.poses or args.query_poses:
        raise CLIError("--poses and --query-poses do not apply with --http: the map's places carry their own "
                       "poses, and the queries' come from a recording's --pose-topic")
    with api_client(settings) as api:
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
            submitted = api.evaluate(args.map, methods, read_upload(args.query), version=args.map_version,
                                     tolerance=args.tolerance, ground_truth=ground_truth, seed=args.seed)
        job = submitted["job"]
        print(f"evaluation job {job['id']} queued for map {job['map']} v{job['version']}: "
              f"{dashboard_url(settings, job)}", file=sys.stderr)
        job = follow_job(api, job["id"], say)
        if job["status"] != "succeeded":
            raise RuntimeFailure(f"evaluation job {job['id']} {job['status']}: {job['error']} "
                                 f"(vprloc jobs logs {job['id']})")
        evaluation = api.evaluation(job["id"])
        doc = evaluation["results"]
        print_results({name: {k: v for k, v in res.items() if k != "per_query"}
                       for name, res in doc["methods"].items()})
        if args.json:
            write_json(args.json, doc)
            say(f"wrote {args.json}")
        for flag, plot in ((args.plot, "pr"), (args.plot_selection, "selection")):
            if flag:
                if plot not in evaluation["plots"]:
                    raise CLIError(f"the evaluation has no {plot} plot (selection needs a music/a_music method)")
                api.download(evaluation["plots"][plot], flag)
                say(f"wrote {flag}")
    return 0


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
    from ..vpr.metrics import GroundTruth

    if args.radius_m is not None or (poses is not None and args.tolerance is None and not args.ground_truth):
        from ..vpr.position_error import GROUND_TRUTH_RADIUS_M, ground_truth_from_poses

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


def _gt_label(args) -> str:
    from ..vpr.position_error import GROUND_TRUTH_RADIUS_M

    if args.ground_truth:
        return f"file {args.ground_truth}"
    if args.tolerance is not None:
        return f"aligned +-{args.tolerance}"
    return f"places within {args.radius_m or GROUND_TRUTH_RADIUS_M:g} m of the query's pose"


def _load_traversals(args, say):
    from ..vpr.datasets import read_traversal, synthetic_route

    if args.synthetic:
        if args.reference or args.query:
            raise CLIError("--synthetic excludes --reference and --query")
        say(f"synthetic route: {args.synthetic} places, seed {args.seed}")
        references, queries = synthetic_route(args.synthetic, seed=args.seed)
        return references, queries, {"synthetic": args.synthetic}, None
    if not (args.reference and args.query):
        raise CLIError("give --reference DIR and --query DIR (or --precomputed DIR, or --synthetic N)")
    recorded = [rec.is_recording(p) for p in (args.reference, args.query)]
    topic_flags = (args.image_topic, args.pose_topic, args.every, args.query_image_topic, args.query_pose_topic)
    if any(recorded) or any(topic_flags) or args.poses or args.query_poses:
        if args.slice:
            raise CLIError("--slice applies to two folders of images; subsample a recording with --every")
        settings = settings_from(args)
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
        from ..vpr.images import EncodedImages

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
