"""The ``vprloc`` command line: a verb group per module, each adding its own sub-parser.

``vprloc eval`` (:mod:`.evaluate`) scores methods side by side; ``serve`` and ``migrate``
(:mod:`.serve`) run the server and bring its database to head; ``keys``, ``map`` and ``jobs``
manage what was made, on the data directory or through a server's API (``--http``), with the same
text either way and ``--json`` for scripts; ``worker`` runs jobs, ``localize`` streams frames as a
robot, ``demo`` shows the whole product. Flags that set a setting are made from its field
(:mod:`.settings`).

Every failure a user can meet ends with one line ``vprloc: error: ...`` naming what to do, exit
status 2 for a usage error and 1 for a runtime one (:mod:`.failures`). Heavy imports (torch) wait
for the verbs that compute, so ``vprloc --help`` answers at once.
"""
from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from . import demo, evaluate, jobs, keys, localize, maps, serve, worker
from .failures import report
from .parsing import ARGV, Parser, leaf_parser

#: The verb groups, in the order ``vprloc --help`` lists them; each has ``register(subparsers)``.
VERBS = (evaluate, serve, keys, maps, jobs, worker, localize, demo)


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="vprloc", description="Visual place recognition localization service")
    sub = parser.add_subparsers(dest="command", required=True)
    for verbs in VERBS:
        verbs.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    ARGV[:] = list(sys.argv[1:] if argv is None else argv)
    args, unknown = parser.parse_known_args(argv)
    leaf = leaf_parser(parser, args)
    if unknown:  # named by the verb they were given to, with its --help (not the top-level one)
        leaf.error(f"unrecognized arguments: {' '.join(unknown)}")
    if getattr(args, "check", None):
        args.check(leaf, args)
    if getattr(args, "computes", False):
        import torch

        # Inference parallelises over queries and frames in our own threads; torch's intra-op pool only adds
        # wake-up latency on small ops (training raises it for its large GEMMs). See techniques/droso.py.
        torch.set_num_threads(1)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        print("vprloc: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        return report(exc)
