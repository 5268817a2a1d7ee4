"""``vprloc jobs list|show|logs|cancel|delete``: training and evaluation jobs, on the database directly
or through the API (:mod:`service.cli.target`)."""
from __future__ import annotations

import argparse
import sys
import time

from .output import table, when
from .parsing import count, enum_values, positive
from .target import answer, manage_flags, manager


def register(sub) -> None:
    jobs = sub.add_parser("jobs", help="training and evaluation jobs: list, show, logs, cancel, delete"
                          ).add_subparsers(dest="jobs_command", required=True)
    jl = jobs.add_parser("list", help="jobs, newest first")
    jl.add_argument("--kind", choices=enum_values("service.db.models", "JobKind"), metavar="KIND",
                    help="only jobs of this kind: %(choices)s")
    jl.add_argument("--status", choices=enum_values("service.db.models", "JobStatus"), metavar="STATUS",
                    help="only jobs in this state: %(choices)s")
    jl.add_argument("--map", help="only jobs on this map")
    jl.add_argument("--limit", type=count, default=20, help="at most this many (default 20)")
    manage_flags(jl)
    jl.set_defaults(func=list_jobs)
    for verb, func, text in (("show", show, "a job's state, stage, timings and error"),
                             ("cancel", cancel, "cancel a queued or running job"),
                             ("delete", delete, "delete a finished job (an evaluation with its results)"),
                             ("logs", logs, "print a job's log (--follow: until it ends)")):
        jp = jobs.add_parser(verb, help=text)
        jp.add_argument("id", type=count, metavar="ID")
        manage_flags(jp, json_flag=verb == "show")
        if verb == "logs":
            jp.add_argument("--follow", "-f", action="store_true", help="keep printing new lines until the job ends")
            jp.add_argument("--poll-s", dest="follow_poll_s", type=positive, default=1.0, help=argparse.SUPPRESS)
        jp.set_defaults(func=func)


def _row(j: dict) -> tuple[str, ...]:
    target = f"{j['map']} v{j['version']}" if j.get("map") else "-"
    took = f"{j['run_seconds']:.0f}s" if j.get("run_seconds") is not None else "-"
    state = j["status"] + (" (cancel requested)" if j["cancel_requested"] and j["status"] == "running" else "")
    return (str(j["id"]), j["kind"], state, target, f"{round(100 * j['progress'])}%", took,
            when(j["created_at"]), (j["error"] or j["stage"] or "")[:60])


def list_jobs(args) -> int:
    return answer(args, lambda where: where.list_jobs(kind=args.kind, status=args.status, map_name=args.map,
                                                      limit=args.limit),
                  lambda jobs: table(("ID", "KIND", "STATUS", "MAP", "DONE", "RAN", "CREATED", "STAGE / ERROR"),
                                     [_row(j) for j in jobs], "no jobs"))


def show(args) -> int:
    return answer(args, lambda where: where.job(args.id), _print_job)


def _print_job(j: dict) -> None:
    from ..http_client import stage_text

    target = f"map {j['map']} v{j['version']}" if j.get("map") else "no map"
    print(f"job {j['id']}: {j['kind']} {target}, {j['status']}, {round(100 * j['progress'])}% "
          f"(attempt {j['attempts']} of {j['max_attempts']})")
    print(f"  stage:    {stage_text(j['stage'], j['message']) or '-'}")
    print(f"  created:  {when(j['created_at'])}   started: {when(j['started_at'])}   "
          f"finished: {when(j['finished_at'])}")
    if j.get("params", {}).get("techniques"):
        print(f"  techniques: {', '.join(j['params']['techniques'])}")
    if j.get("params", {}).get("methods"):
        print(f"  methods:  {', '.join(j['params']['methods'])}")
    if j["error"]:
        print(f"  error:    {j['error']}")
    print(f"  log:      vprloc jobs logs {j['id']}")


def cancel(args) -> int:
    with manager(args) as where:
        j = where.cancel_job(args.id)
    if j["status"] == "cancelled":
        print(f"job {j['id']} cancelled")
    else:
        print(f"job {j['id']}: cancel requested; it stops at its next progress report")
    return 0


def delete(args) -> int:
    with manager(args) as where:
        where.delete_job(args.id)
    print(f"deleted job {args.id}")
    return 0


def new_log_lines(seen: list[str], tail: list[str]) -> list[str]:
    """The lines of a job's log ``tail`` (a rolling window) after the last one already printed (log
    lines carry their elapsed time, so a line repeats only by accident)."""
    if seen and seen[-1] in tail:
        return tail[len(tail) - tail[::-1].index(seen[-1]):]
    return tail


def logs(args) -> int:
    with manager(args) as where:
        printed: list[str] = []
        while True:
            j = where.job(args.id)
            lines = (j["log_tail"] or "").splitlines()
            for line in new_log_lines(printed, lines):
                print(line, flush=True)
            printed = lines
            if not args.follow or j["status"] in ("succeeded", "failed", "cancelled"):
                break
            time.sleep(args.follow_poll_s)
    if args.follow:
        print(f"job {j['id']} {j['status']}" + (f": {j['error']}" if j["error"] else ""), file=sys.stderr)
        return 0 if j["status"] == "succeeded" else 1
    return 0
