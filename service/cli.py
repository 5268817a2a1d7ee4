"""The ``vprloc`` command line.

``vprloc eval`` trains or builds each method on a reference traversal, scores a query traversal and
prints the field's metrics side by side (see :mod:`service.vpr.evaluation`). Every error a user can
cause (a missing folder, an unreadable image, an unknown method, a ground truth of the wrong length)
ends with one line ``vprloc: error: ...`` and exit status 2.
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
    """A user error: printed as one line, exit status 2."""


def split_methods(text: str) -> list[str]:
    """Split ``a,music(b,c),d`` at top-level commas only."""
    out, depth, cur = [], 0, []
    for ch in text:
        if ch == "(":
            depth += 1
        elif ch == ")":
            depth -= 1
            if depth < 0:
                raise CLIError(f"unbalanced ')' in --methods '{text}'")
        if ch == "," and depth == 0:
            out.append("".join(cur).strip())
            cur = []
        else:
            cur.append(ch)
    if depth != 0:
        raise CLIError(f"unbalanced '(' in --methods '{text}'")
    out.append("".join(cur).strip())
    methods = [m for m in out if m]
    if not methods:
        raise CLIError("--methods is empty")
    if len(set(methods)) != len(methods):
        raise CLIError(f"--methods lists a method twice: '{text}'")
    return methods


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

    methods = split_methods(args.methods)
    for m in methods:
        try:
            parse_method(m)
        except ValueError as exc:
            raise CLIError(str(exc)) from exc
    say = Reporter(args.quiet)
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


def _load_traversals(args, say):
    from .vpr.datasets import load_traversal, synthetic_route

    if args.synthetic:
        if args.reference or args.query:
            raise CLIError("--synthetic excludes --reference and --query")
        say(f"synthetic route: {args.synthetic} places, seed {args.seed}")
        references, queries = synthetic_route(args.synthetic, seed=args.seed)
        return references, queries, {"synthetic": args.synthetic}
    if not (args.reference and args.query):
        raise CLIError("give --reference DIR and --query DIR (or --precomputed DIR, or --synthetic N)")
    say(f"reading {args.reference} and {args.query}")
    _, references = load_traversal(args.reference)
    _, queries = load_traversal(args.query)
    return references, queries, {"reference": str(args.reference), "query": str(args.query),
                                 "n_references": len(references), "n_queries": len(queries)}


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got '{text}'") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative number, got {value}")
    return value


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
    ev.add_argument("--seed", type=_positive_int, default=0, help="seed of the trained techniques (default 0)")
    ev.add_argument("--json", metavar="OUT", help="write the results as JSON")
    ev.add_argument("--plot", metavar="PNG", help="write the PR curves of all methods")
    ev.add_argument("--plot-selection", metavar="PNG", help="write the technique chosen per frame (MuSIC/A-MuSIC)")
    ev.add_argument("--quiet", action="store_true", help="no progress on stderr")
    ev.set_defaults(func=cmd_eval)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "command", None) == "eval" and args.tolerance is None and args.ground_truth is None:
        if args.synthetic:
            args.tolerance = 1
        else:
            parser.error("eval needs --tolerance K or --ground-truth FILE")
    try:
        return args.func(args)
    except CLIError as exc:
        print(f"vprloc: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except (ValueError, FileNotFoundError, NotADirectoryError, PermissionError) as exc:
        print(f"vprloc: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("vprloc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
