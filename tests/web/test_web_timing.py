"""Dashboard page-load times with 50 maps and 200 jobs in the database, and gRPC latency while it polls.

Measured and reported (printed, and written as JSON next to the test's tmp files), not asserted
tightly: the machine is shared. The only assertions are generous ceilings that catch a page doing
something quadratic. Run with ``-s`` to see the table.
"""
from __future__ import annotations

import json
import statistics
import time

import httpx
import numpy as np
import pytest
from sqlalchemy import update

from service.config import Settings
from service.db.models import Job, JobKind, JobStatus, utcnow
from service.jobs import catalog
from service.jobs.queue import JobQueue
from service.vpr.datasets import synthetic_route
from tests.support.server import RunningServer, encode_all
from tests.support.web import WEB_TEST_ENV, chromium, require_browser, sign_in

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

N_MAPS, N_JOBS, REPEAT = 50, 200, 7
PAGES = ["/ui/maps", "/ui/maps/m00", "/ui/jobs", "/ui/jobs/{job}", "/ui/evaluations", "/ui/sessions"]


def pct(values, q):
    return float(np.percentile(values, q)) if values else None


@pytest.fixture(scope="module")
def loaded(tmp_path_factory):
    """A server (no executor: jobs stay as written) holding 50 maps, 200 jobs and one trained map."""
    with pytest.MonkeyPatch.context() as mp:
        for name, value in WEB_TEST_ENV.items():
            mp.setenv(name, value)
        mp.setenv("VPRLOC_JOBS_EMBEDDED", "0")
        with RunningServer(Settings(data_dir=tmp_path_factory.mktemp("web-timing"))) as srv:
            ctx = srv.ctx
            refs, queries = synthetic_route(12, seed=1)
            images = [(f"p{i:03d}.png", b) for i, b in enumerate(encode_all(refs))]
            versions = []
            for m in range(N_MAPS):
                info = ctx.store.create_version(f"m{m:02d}", images[:4] if m else images, None, f"map {m}")
                versions.append(catalog.sync_version(ctx.db, info))
            ctx.store.train_version("m00", 1, techniques=("hog", "sad"))
            queue = JobQueue(ctx.db)
            ids = []
            for j in range(N_JOBS):
                m = j % N_MAPS
                job = queue.submit(JobKind.TRAIN if j % 4 else JobKind.EVALUATE,
                                   {"map": f"m{m:02d}", "version": 1, "techniques": ["hog", "sad"], "params": {}, "seed": 0},
                                   map_version_id=versions[m].id)
                ids.append(job.id)
            with ctx.db() as db, db.begin():  # most jobs done, with a full log tail, like a real history
                log = "\n".join(f"[{i:7.1f}s] fit:region_drosonet: epoch {i}/60 loss {3 / (i + 1):.4f}" for i in range(1, 120))
                db.execute(update(Job).where(Job.id.in_(ids[:-5])).values(
                    status=JobStatus.SUCCEEDED, progress=1.0, stage="done", message="done", log_tail=log[-8000:],
                    started_at=utcnow(), finished_at=utcnow(), result={"techniques": {"hog": {"fit_seconds": 0.1, "bytes": 10}}}))
            srv.queries = encode_all(queries, ".png")
            srv.active_job = ids[-1]  # still queued: its page keeps polling
            yield srv


def signed_in_client(srv) -> httpx.Client:
    http = httpx.Client(base_url=srv.http_url, timeout=30)
    response = http.post("/ui/signin", data={"key": srv.create_key("operator"), "next": "/ui/maps"})
    assert response.status_code == 303
    http.cookies.set("vprloc_dashboard", response.cookies["vprloc_dashboard"])
    return http


def test_page_loads_with_50_maps_and_200_jobs(loaded, tmp_path):
    http = signed_in_client(loaded)
    report = {"maps": N_MAPS, "jobs": N_JOBS, "server_ms": {}, "browser_ms": {}}
    for page in PAGES:
        path = page.format(job=loaded.active_job)
        times = []
        for _ in range(REPEAT):
            t0 = time.perf_counter()
            response = http.get(path)
            times.append((time.perf_counter() - t0) * 1e3)
            assert response.status_code == 200, (path, response.text[:300])
        report["server_ms"][page] = {"median": statistics.median(times), "max": max(times)}
    assert http.get("/ui/jobs").text.count("data-job-row=") == 100  # the list is paged, not all 200

    require_browser()
    with chromium() as browser:
        context = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=loaded.http_url)
        page = context.new_page()
        sign_in(page, loaded.create_key("operator"))
        for name in PAGES:
            loads = []
            for _ in range(3):
                page.goto(name.format(job=loaded.active_job))
                page.wait_for_load_state("load")
                nav = page.evaluate("""() => { const n = performance.getEntriesByType('navigation')[0];
                    return {ttfb: n.responseStart - n.requestStart, dcl: n.domContentLoadedEventEnd - n.startTime,
                            load: n.loadEventEnd - n.startTime}; }""")
                loads.append(nav)
            report["browser_ms"][name] = {k: statistics.median(x[k] for x in loads) for k in ("ttfb", "dcl", "load")}
        context.close()

    print("\npage                     server median / max ms   browser ttfb / DOMContentLoaded / load ms")
    for name in PAGES:
        s, b = report["server_ms"][name], report["browser_ms"][name]
        print(f"{name:24s} {s['median']:8.1f} / {s['max']:6.1f}        {b['ttfb']:6.1f} / {b['dcl']:6.1f} / {b['load']:6.1f}")
    (tmp_path / "web_timing.json").write_text(json.dumps(report, indent=1))
    print(f"written: {tmp_path / 'web_timing.json'}")
    for name in PAGES:  # a generous ceiling (the target is 300 ms; the machine is shared)
        assert report["server_ms"][name]["median"] < 3000, (name, report["server_ms"][name])


def test_grpc_latency_while_the_live_views_poll(loaded, tmp_path):
    from service.client import LocalizationClient

    robot_key = loaded.create_key("robot")  # both runs stream as the same robot: one key owns its session

    def stream_latencies(n: int = 60) -> tuple[list[float], list[float]]:
        server, rtt = [], []
        with LocalizationClient(loaded.grpc_target, robot_key) as client:
            with client.session("robot-timing", "m00", techniques=["hog", "sad"]) as stream:
                for i in range(n):
                    t0 = time.perf_counter()
                    answer = stream.localize(loaded.queries[i % len(loaded.queries)])
                    rtt.append((time.perf_counter() - t0) * 1e3)
                    assert "error" not in answer, answer
                    server.append(answer["latency_ms"])
                    time.sleep(0.02)
        return server[5:], rtt[5:]  # after the warm-up

    quiet_server, quiet_rtt = stream_latencies()
    require_browser()
    with chromium() as browser:
        context = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=loaded.http_url)
        first = context.new_page()
        sign_in(first, loaded.create_key("operator"))
        first.goto("/ui/sessions")  # polls /api/v1/sessions every second
        for path in (f"/ui/jobs/{loaded.active_job}", "/ui/jobs"):  # poll the job every second / active rows
            context.new_page().goto(path)
        busy_server, busy_rtt = stream_latencies()
        context.close()
    report = {
        "quiet": {"server_p50": pct(quiet_server, 50), "server_p99": pct(quiet_server, 99),
                  "rtt_p50": pct(quiet_rtt, 50), "rtt_p99": pct(quiet_rtt, 99)},
        "three_live_pages": {"server_p50": pct(busy_server, 50), "server_p99": pct(busy_server, 99),
                             "rtt_p50": pct(busy_rtt, 50), "rtt_p99": pct(busy_rtt, 99)},
    }
    print("\ngRPC frame latency (ms), hog+sad on a 12-place map:")
    for label, r in report.items():
        print(f"  {label:17s} server p50 {r['server_p50']:6.2f}  p99 {r['server_p99']:6.2f}   "
              f"round trip p50 {r['rtt_p50']:6.2f}  p99 {r['rtt_p99']:6.2f}")
    (tmp_path / "web_grpc_latency.json").write_text(json.dumps(report, indent=1))
    assert report["three_live_pages"]["server_p50"] < 500  # a ceiling only; see the printed figures
