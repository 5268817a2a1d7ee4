"""``vprloc demo``: a synthetic route, its map and training, the server and a robot streaming over
gRPC, in one command (:mod:`service.demo`)."""
from __future__ import annotations

from .failures import RuntimeFailure
from .output import Reporter
from .parsing import non_negative_int
from .settings import PORTS, STORE, flags, settings_from


def register(sub) -> None:
    dm = sub.add_parser("demo", help="synthetic route -> map -> training -> server -> a robot streaming over gRPC")
    dm.add_argument("--places", type=non_negative_int, default=200)
    dm.add_argument("--seed", type=non_negative_int, default=0)
    dm.add_argument("--once", action="store_true", help="exit after the robot's run instead of serving on")
    dm.add_argument("--quiet", action="store_true")
    flags(dm, *STORE, *PORTS)
    dm.set_defaults(func=run, computes=True)


def run(args) -> int:
    from ..demo import run_demo
    from ..startup import StartupError

    try:
        return run_demo(settings_from(args), places=args.places, once=args.once, seed=args.seed,
                        say=Reporter(args.quiet))
    except StartupError as exc:  # a taken port, a bad TLS file
        raise RuntimeFailure(str(exc)) from None
