"""What stalls every robot at once is kept small and is visible (issue 22's soak).

A full garbage collection walked the ~290 000 objects a server holds after its imports and took ~270 ms
twice a minute under the soak's load: every frame in flight waited. ``vprloc serve`` freezes what is alive
once its maps are loaded (:mod:`service.heap`), and ``/metrics`` shows the event loop's lag, every
collection's pause and every session checkpoint, so an operator sees such a stall for what it is.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families

from service.client import LocalizationClient
from tests.security.support import make_key
from tests.support import REPO
from tests.support.server import build_map, encode_all
from tests.support.waits import wait_for, wait_ready_line

pytestmark = pytest.mark.timeout(600)


def test_freezing_keeps_collecting_what_is_made_afterwards():
    """In a process of its own (freezing this one would keep every later test's cycles): the start-up
    heap is frozen, and a reference cycle made afterwards is still collected."""
    code = (
        "import gc, weakref\n"
        "import service.app\n"
        "from service.heap import freeze_startup_heap\n"
        "frozen = freeze_startup_heap()\n"
        "class Node: pass\n"
        "a, b = Node(), Node(); a.other, b.other = b, a\n"
        "gone = weakref.ref(a); del a, b\n"
        "gc.collect()\n"
        "print(frozen, gone() is None, gc.get_freeze_count() >= frozen)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=True,
                         env={**os.environ, "PYTHONPATH": str(REPO)}).stdout.split()
    assert int(out[0]) > 50_000, out  # the serving stack's imports, out of the collector's sight
    assert out[1:] == ["True", "True"], out


def histograms(text: str) -> dict[tuple[str, tuple], float]:
    """{(sample name, its labels): value} of a scrape."""
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}


def test_a_served_process_is_frozen_and_its_pauses_are_on_metrics(tmp_path):
    data = tmp_path / "data"
    _, queries = build_map(data, "street", places=20, techniques=("hog", "sad"))
    robot, scrape_key = make_key(data, "robot"), make_key(data, "metrics")
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--data-dir", str(data), "--grpc-port", "0", "--http-port",
         "0", "--session-checkpoint-s", "0.2"],
        cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO), "VPRLOC_JOBS_EMBEDDED": "0", "PYTHONUNBUFFERED": "1"},
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        reader, ready = wait_ready_line(proc)
        target = re.search(r"gRPC (\S+:\d+)", ready.string).group(1)
        http_url = re.search(r"HTTP (http://\S+:\d+)", ready.string).group(1)
        frozen = int(reader.wait_line(r"garbage collector: (\d+) start-up objects frozen",
                                      "the server never froze its start-up heap").group(1))
        assert frozen > 50_000
        with LocalizationClient(target, robot) as client, client.session("r1", "street") as stream:
            for frame in encode_all(queries[:5]):
                assert "error" not in stream.localize(frame)

        def scrape() -> dict:
            response = httpx.get(f"{http_url}/metrics", headers={"authorization": f"Bearer {scrape_key}"})
            assert response.status_code == 200, response.text
            return histograms(response.text)

        def seen() -> dict | None:  # every series has counted something (each comes on its own tick)
            got = scrape()
            wanted = (("vprloc_event_loop_lag_seconds_count", ()),
                      ("vprloc_gc_pause_seconds_count", (("generation", "0"),)),
                      ("vprloc_session_checkpoint_seconds_count", ()))
            return got if all(got.get(k, 0) > 0 for k in wanted) else None

        got = wait_for(seen, "the server's pauses never reached /metrics", alive=lambda: proc.poll() is None)
        assert got[("vprloc_gc_frozen_objects", ())] > 50_000  # fewer than at first: frozen ones are still freed
        # a tick is late by what held the loop, never by more than the test's whole run
        assert 0 <= got[("vprloc_event_loop_lag_seconds_sum", ())] < got[("vprloc_event_loop_lag_seconds_count", ())]
    finally:
        proc.terminate()
        proc.wait(60)
