"""``vprloc worker``: the job executor on its own (another machine sharing the database and models store)."""
from __future__ import annotations

import sys
from pathlib import Path

from .settings import EXECUTOR, STORE, executor_settings_from, flags, settings_from


def register(sub) -> None:
    wk = sub.add_parser("worker", help="run training and evaluation jobs from the shared database (no serving)")
    flags(wk, *STORE, "concurrency", *EXECUTOR)
    wk.set_defaults(func=run, computes=True)


def run(args) -> int:
    import logging
    import signal

    from ..db.engine import ensure_schema
    from ..ops.jobs import make_executor  # mirrors each trained version into the database

    settings = settings_from(args)
    Path(settings.data_dir).mkdir(parents=True, exist_ok=True)
    migrated = ensure_schema(settings.resolved_database_url)  # an empty or older schema: to head, under the lock
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    if migrated:
        print(f"vprloc worker: {migrated}", file=sys.stderr, flush=True)
    executor = make_executor(settings.resolved_database_url, settings.data_dir, executor_settings_from(args))
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: executor.request_stop())
    print(f"vprloc worker: running jobs from {settings.data_dir} {executor.describe()} "
          f"({executor.settings.concurrency} at a time)", flush=True)
    executor.run_forever()
    executor.stop()
    print("vprloc worker: stopped (running jobs requeued)", flush=True)
    return 0
