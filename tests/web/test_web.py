"""The dashboard in a real headless browser (Playwright driving Debian's chromium) against a real server.

One server and one browser for the module; the tests run in file order and build on each other
(the map uploaded and trained by the flow test is the one evaluated, localized against and
screenshotted later). Screenshots of every page at 1280x800 and 390x844 go to a pytest tmp folder
whose path is printed (``-s`` shows it).
"""
from __future__ import annotations

import csv
import io
import json
import re
import time
from pathlib import Path

import pytest

from service.config import Settings
from service.vpr.datasets import synthetic_route
from tests.support import SHARED_DATA
from tests.support.server import RunningServer, encode_all
from tests.support.waits import patience_s, wait_for
from tests.support.web import (AXE_JS, WEB_TEST_ENV, axe_violations, chromium, require_browser, screenshot, sign_in,
                               zip_bytes)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

require_browser()

from playwright.sync_api import expect  # noqa: E402  (after the skip: Playwright may be absent)

STATE: dict = {}
PLACES = 20
TRAIN_TIMEOUT_MS = int(patience_s() * 1000)  # an outer bound (VPRLOC_TEST_PATIENCE_S): the event is 100 %


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        for name, value in WEB_TEST_ENV.items():
            mp.setenv(name, value)
        roots = (tmp_path_factory.mktemp("web-datasets"),)  # where admins may name server-side folders
        with RunningServer(Settings(data_dir=tmp_path_factory.mktemp("web-data"), dataset_roots=roots)) as srv:
            yield srv


@pytest.fixture(scope="module")
def browser():
    with chromium() as b:
        yield b


@pytest.fixture(scope="module")
def shots(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("web-screenshots")
    print(f"\ndashboard screenshots: {folder}")
    return folder


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """A tiny synthetic route as zips of references and queries, plus broken uploads."""
    folder = tmp_path_factory.mktemp("web-files")
    refs, queries = synthetic_route(PLACES, seed=3)
    out = {
        "refs": folder / "reference.zip",
        "queries": folder / "query.zip",
        "broken": folder / "broken.png",
        "text": folder / "notes.txt",
    }
    out["refs"].write_bytes(zip_bytes([(f"ref{i:03d}.png", b) for i, b in enumerate(encode_all(refs))]))
    out["queries"].write_bytes(zip_bytes([(f"q{i:03d}.png", b) for i, b in enumerate(encode_all(queries))]))
    out["broken"].write_bytes(b"this is not a PNG at all" * 10)
    out["text"].write_text("not an image\n")
    STATE["queries"] = queries
    return out


@pytest.fixture(scope="module")
def operator_key(server) -> str:
    return server.create_key("operator")


@pytest.fixture
def page(browser, server, operator_key):
    """A fresh browser context, signed in with an operator key."""
    context = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=server.http_url)
    page = context.new_page()
    page.set_default_timeout(30_000)
    sign_in(page, operator_key)
    yield page
    context.close()


def wait_true(page, expression: str, timeout_s: float | None = None) -> None:
    """Poll ``expression`` through page.evaluate (wait_for_function would eval() in the page, which its CSP forbids)."""
    timeout_s = patience_s() if timeout_s is None else timeout_s  # an outer bound: the event is the expression
    deadline = time.monotonic() + timeout_s
    while not page.evaluate(expression):
        if time.monotonic() > deadline:
            raise AssertionError(f"still false after {timeout_s} s: {expression}")
        page.wait_for_timeout(100)


def no_stack_trace(page) -> None:
    text = page.inner_text("body")
    assert "Traceback" not in text and 'File "' not in text, text[:2000]


def upload_map(page, name: str, path: Path | list[Path]) -> None:
    page.goto("/ui/maps")
    page.fill("#map-name", name)
    page.set_input_files("#map-files", path)
    page.click("#upload-form button[type=submit]")
    page.wait_for_url(re.compile(rf"/ui/maps/{re.escape(name)}"), timeout=60_000)


def start_training(page, version: int, techniques: tuple[str, ...], epochs: int | None) -> int:
    form = page.locator(f"#v{version} form[data-train]")
    for box in form.locator("input[name=techniques]").all():
        box.set_checked(box.get_attribute("value") in techniques)
    if epochs is not None:
        form.locator("input[name=epochs]").fill(str(epochs))
    form.locator("button[type=submit]").click()
    page.wait_for_url(re.compile(r"/ui/jobs/\d+$"))
    return int(page.url.rsplit("/", 1)[1])


def wait_done(page, timeout_ms: int = TRAIN_TIMEOUT_MS) -> set[int]:
    """The live status reaches 100% and 'succeeded' with no page reload; returns the percentages seen."""
    page.evaluate("window.__sameDocument = true")
    seen = set()
    deadline = time.monotonic() + timeout_ms / 1e3
    while time.monotonic() < deadline:
        value = int(page.locator("#progress").get_attribute("aria-valuenow"))
        seen.add(value)
        if value == 100:
            break
        page.wait_for_timeout(200)
    expect(page.locator("#progress")).to_have_attribute("aria-valuenow", "100", timeout=5_000)
    expect(page.locator("#job-live [data-field=status]")).to_have_text("succeeded", timeout=30_000)
    assert page.evaluate("window.__sameDocument === true"), "the page reloaded instead of updating in place"
    job = page.request.get("/api/v1/jobs/" + page.url.rsplit("/", 1)[1]).json()
    assert job["status"] == "succeeded" and job["progress"] == 1.0  # the bar shows the API's figure
    return seen


def start_evaluation(page, map_version: str, queries, methods: list[str], ground_truth: Path | None = None) -> int:
    page.goto("/ui/evaluations")
    page.select_option("#eval-map", map_version)
    page.set_input_files("#eval-files", queries)
    boxes = page.locator("input[name=method]")
    offered = [b.get_attribute("value") for b in boxes.all()]
    for box in boxes.all():
        box.set_checked(box.get_attribute("value") in methods)
    page.fill("#eval-more", ",".join(m for m in methods if m not in offered))
    if ground_truth is not None:
        page.set_input_files("#eval-gt", ground_truth)
    page.click("#eval-form button[type=submit]")
    page.wait_for_url(re.compile(r"/ui/evaluations/\d+$"), timeout=60_000)
    return int(page.url.rsplit("/", 1)[1])


def check_results(page, methods: list[str], timeout_ms: int = TRAIN_TIMEOUT_MS) -> None:
    page.evaluate("window.__sameDocument = true")
    expect(page.locator("#results-table")).to_be_visible(timeout=timeout_ms)
    assert page.evaluate("window.__sameDocument === true"), "the results should appear without a reload"
    rows = page.locator("#results-table tbody tr")
    expect(rows).to_have_count(len(methods))
    shown = [r.inner_text() for r in page.locator("#results-table tbody th").all()]
    assert shown == methods
    headers = page.locator("#results-table thead th").all_inner_texts()
    assert headers == ["Method", "R@1", "AUC (VPR-Bench)", "AUC (standard)", "EP", "ms / query", "technique runs"]
    for plot in ("#pr-plot", "#selection-plot"):
        img = page.locator(plot)
        expect(img).to_be_visible()
        wait_true(page, f"document.querySelector('{plot}').complete && "
                               f"document.querySelector('{plot}').naturalWidth > 100")


# ------------------------------------------------------------------------------------ the tests

def test_sign_in_rejects_bad_keys_and_signs_out(browser, server, shots):
    context = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=server.http_url)
    page = context.new_page()
    page.goto("/ui/maps")
    assert "/ui/signin" in page.url  # not signed in: sent to the sign-in page
    screenshot(page, shots, "signin")
    page.click("#signin-form button[type=submit]")  # empty: validated before it submits
    expect(page.locator("#signin-form [data-form-error]")).to_have_text("Enter an API key.")
    assert "/ui/signin" in page.url
    page.fill("#key", "vprloc_not-a-real-key")
    page.click("#signin-form button[type=submit]")
    expect(page.locator("#signin-error")).to_contain_text("not valid")
    page.fill("#key", server.create_key("robot"))
    page.click("#signin-form button[type=submit]")
    expect(page.locator("#signin-error")).to_contain_text("operator or admin")
    sign_in(page, server.create_key("operator"))
    cookie = next(c for c in context.cookies() if c["name"] == "vprloc_dashboard")
    assert cookie["httpOnly"] and cookie["secure"] and cookie["sameSite"] == "Strict"
    assert page.evaluate("document.cookie") == ""  # no script can read it
    expect(page.locator("h1")).to_have_text("Maps")
    page.click("header form.signout button")
    page.wait_for_url(re.compile(r"/ui/signin"))
    page.goto("/ui/jobs")
    assert "/ui/signin" in page.url
    # the API no longer accepts the old cookie either
    assert page.request.get(f"{server.http_url}/api/v1/maps").status == 401
    context.close()


def test_upload_train_and_evaluate_a_synthetic_route(page, files, shots, server):
    upload_map(page, "route", files["refs"])
    expect(page.locator("#v1 .badge")).to_have_text("created")
    thumbs = page.locator("#v1 .thumbs img")
    expect(thumbs).to_have_count(6)
    wait_true(page, "[...document.querySelectorAll('#v1 .thumbs img')].every(i => i.complete && i.naturalWidth > 0)")
    job = start_training(page, 1, ("region_drosonet", "hog", "sad"), epochs=5)
    screenshot(page, shots, "job-running")
    seen = wait_done(page)
    print(f"progress bar values seen while training: {sorted(seen)}")
    assert any(0 < v < 100 for v in seen), f"the bar jumped straight to 100%: {sorted(seen)}"
    expect(page.locator("#loss-plot")).to_be_visible(timeout=30_000)
    wait_true(page, "document.querySelector('#loss-plot').complete && document.querySelector('#loss-plot').naturalWidth > 0")
    expect(page.locator("#job-live [data-field=eta]")).to_have_text("done")
    screenshot(page, shots, "job-done")
    STATE["train_job"] = job
    page.goto("/ui/maps/route")
    expect(page.locator("#v1 .badge").first).to_have_text("ready")
    expect(page.locator("#v1 table tbody tr")).to_have_count(3)
    screenshot(page, shots, "map")

    methods = ["region_drosonet", "hog", "sic(hog)", "a_music(region_drosonet,hog,sad)"]
    evaluation = start_evaluation(page, "route@1", files["queries"], methods)
    screenshot(page, shots, "evaluation-running")
    check_results(page, methods)
    screenshot(page, shots, "evaluation-results")
    STATE["evaluation"] = evaluation
    # the downloads: the API's JSON, and one CSV row per method
    doc = page.request.get(f"/ui/evaluations/{evaluation}/results.json").json()
    assert list(doc["methods"]) == methods and doc["dataset"]["n_queries"] == PLACES
    response = page.request.get(f"/ui/evaluations/{evaluation}/results.csv")
    assert "attachment" in response.headers["content-disposition"]
    rows = list(csv.DictReader(io.StringIO(response.text())))
    assert [r["method"] for r in rows] == methods
    assert all(0 <= float(r["recall_at_1"]) <= 1 for r in rows)
    shown_r1 = page.locator("#results-table tbody tr").nth(1).locator("td").first.inner_text()
    assert shown_r1 == f"{doc['methods']['hog']['recall_at_1']:.3f}"
    no_stack_trace(page)


def test_bad_uploads_are_rejected_with_readable_messages(page, files):
    page.goto("/ui/maps")
    error = page.locator("#upload-form [data-form-error]")
    # checked in the browser before it submits: the name, a missing file, a non-image
    page.fill("#map-name", "Bad Name!")
    page.set_input_files("#map-files", files["refs"])
    page.click("#upload-form button[type=submit]")
    expect(error).to_contain_text("Map name")
    page.fill("#map-name", "broken")
    page.set_input_files("#map-files", [])
    page.click("#upload-form button[type=submit]")
    expect(error).to_contain_text("Choose the reference images")
    page.set_input_files("#map-files", files["text"])
    page.click("#upload-form button[type=submit]")
    expect(error).to_contain_text("'notes.txt' is not an image file")
    # refused by the server: a .png that is no image; the page says which file and why
    page.set_input_files("#map-files", files["broken"])
    page.click("#upload-form button[type=submit]")
    expect(error).to_contain_text("Upload rejected")
    expect(error).to_contain_text("broken.png")
    assert page.url.endswith("/ui/maps")
    assert page.request.get("/api/v1/maps/broken").status == 404  # nothing was stored
    no_stack_trace(page)
    # an evaluation without methods or queries is not sent
    page.goto("/ui/evaluations")
    for box in page.locator("input[name=method]").all():
        box.set_checked(False)
    page.click("#eval-form button[type=submit]")
    expect(page.locator("#eval-form [data-form-error]")).to_contain_text("query images")
    page.set_input_files("#eval-files", files["queries"])
    page.click("#eval-form button[type=submit]")
    expect(page.locator("#eval-form [data-form-error]")).to_contain_text("at least one method")
    # an unknown technique goes to the server, which names it
    page.fill("#eval-more", "sic(nosuch)")
    page.click("#eval-form button[type=submit]")
    expect(page.locator("#eval-form [data-form-error]")).to_contain_text("nosuch")
    # pages of things that do not exist say so
    page.goto("/ui/maps/no-such-map")
    expect(page.locator("#page-error")).to_contain_text("no-such-map")
    no_stack_trace(page)


def test_cancel_a_running_training_job(page, files, shots):
    upload_map(page, "route", files["refs"])  # v2 of the same route
    expect(page.locator("#v2 .badge")).to_have_text("created")
    job = start_training(page, 2, ("region_drosonet",), epochs=1000)
    expect(page.locator("#job-live [data-field=status]")).to_have_text("running", timeout=120_000)
    # past an epoch (a cancel before the training began leaves the version 'created': nothing was trained)
    def message() -> str:
        return page.request.get(f"/api/v1/jobs/{job}").json()["message"] or ""

    wait_for(lambda: "epoch" in message(), f"job {job} never reached an epoch", progress=message)
    page.click("#job-live [data-cancel]")
    expect(page.locator("#job-live [data-field=status]")).to_have_text("cancelled", timeout=60_000)
    expect(page.locator("#job-live [data-cancel]")).to_be_hidden()
    expect(page.locator("#job-result")).to_contain_text("Cancelled")
    screenshot(page, shots, "job-cancelled")
    page.goto("/ui/jobs")
    row = page.locator(f"tr[data-job-row='{job}']")
    expect(row.locator(".badge")).to_have_text("cancelled")
    STATE["cancelled_job"] = job
    # the version says so, may be trained again, and is not offered for evaluation
    page.goto("/ui/maps/route")
    expect(page.locator("#v2 .badge")).to_have_text("cancelled")
    expect(page.locator("#v2 form[data-train]")).to_be_visible()
    page.goto("/ui/evaluations")
    assert page.locator("#eval-map option[value='route@2']").count() == 0


def test_live_sessions_update_without_reload(page, server, shots):
    from service.client import LocalizationClient

    if "train_job" not in STATE:
        pytest.skip("needs the map trained by test_upload_train_and_evaluate_a_synthetic_route")
    queries = STATE["queries"]
    frames = encode_all(queries, ".png")
    page.goto("/ui/sessions")
    expect(page.locator("[data-sessions-empty]")).to_be_visible()
    page.evaluate("window.__sameDocument = true")
    with LocalizationClient(server.grpc_target, server.create_key("robot")) as client:
        with client.session("robot-7", "route", method="a_music") as stream:
            for frame in frames[:5]:
                assert "error" not in stream.localize(frame)
            row = page.locator("#sessions-table tbody tr").first
            expect(row).to_contain_text("robot-7", timeout=10_000)
            expect(row.locator("td").nth(6)).to_have_text("5")
            for frame in frames[5:12]:
                stream.localize(frame)
            expect(row.locator("td").nth(6)).to_have_text("12", timeout=10_000)
            assert row.locator("td").nth(1).inner_text() == "route v1"
            assert row.locator("td").nth(3).inner_text()  # the active techniques
            assert re.fullmatch(r"\d+\.\d ms", row.locator("td").nth(5).inner_text())
            assert page.evaluate("window.__sameDocument === true")
            # at 1280 px the table stays inside its card (scrolling inside it if it must), the page never sideways
            fit = page.evaluate("""(() => {
                const table = document.querySelector('#sessions-table'), card = table.closest('.card');
                const wrap = table.closest('.table-wrap'), root = document.documentElement;
                return {card: card.getBoundingClientRect().right, wrap: wrap.getBoundingClientRect().right,
                        cardOverflow: card.scrollWidth - card.clientWidth, page: root.scrollWidth - root.clientWidth,
                        table: table.getBoundingClientRect().width, wrapWidth: wrap.clientWidth};
            })()""")
            print("sessions table at 1280 px:", fit)
            assert fit["wrap"] <= fit["card"] and fit["cardOverflow"] <= 0 and fit["page"] <= 0, fit
            screenshot(page, shots, "sessions")


def test_a_failed_job_shows_its_reason(page, server, operator_key):
    from sqlalchemy import select

    from service.api.schemas import CREATOR_PARAM
    from service.auth import key_prefix
    from service.db.models import ApiKey, Job, JobKind, JobStatus, utcnow

    with server.ctx.db() as db, db.begin():
        # started by the signed-in operator's key: only that key (or an admin) may cancel it (routers/jobs.py)
        key_id = db.scalars(select(ApiKey.id).where(ApiKey.prefix == key_prefix(operator_key))).one()
        creator = {CREATOR_PARAM: {"key_id": key_id, "prefix": key_prefix(operator_key)}}
        job = Job(kind=JobKind.TRAIN, status=JobStatus.FAILED,
                  params={"map": "route", "version": 1, "techniques": ["hog"], **creator},
                  created_at=utcnow(), started_at=utcnow(), finished_at=utcnow(), attempts=3, max_attempts=3,
                  progress=0.4, stage="fit:hog", message="worker died",
                  error="worker died 3 times (last: killed by signal 9, out of memory?)", log_tail="[ 0.1s] fit:hog: 8/20")
        db.add(job)
        db.flush()
        job_id = job.id
    page.goto(f"/ui/jobs/{job_id}")
    expect(page.locator("#job-live [data-field=status]")).to_have_text("failed")
    expect(page.locator("#job-result .error")).to_contain_text("killed by signal 9")
    expect(page.locator("#job-live [data-cancel]")).to_be_hidden()
    no_stack_trace(page)
    # and cancelling a finished job is refused with the API's sentence, not a stack trace
    response = page.request.post(f"/api/v1/jobs/{job_id}/cancel", headers={"x-vprloc-dashboard": "1"})
    assert response.status == 409 and "already failed" in response.json()["detail"]
    # without the dashboard's header a cookie-only POST is not authenticated (request forgery guard)
    assert page.request.post(f"/api/v1/jobs/{job_id}/cancel").status == 401


def test_admin_evaluates_a_server_side_folder(browser, server):
    if "train_job" not in STATE:
        pytest.skip("needs the map trained by test_upload_train_and_evaluate_a_synthetic_route")
    folder = server.settings.dataset_roots[0] / "queries"
    folder.mkdir()
    for i, data in enumerate(encode_all(STATE["queries"], ".png")):
        (folder / f"q{i:03d}.png").write_bytes(data)
    context = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=server.http_url)
    page = context.new_page()
    sign_in(page, server.create_key("admin"))
    page.goto("/ui/evaluations")
    page.select_option("#eval-map", "route@1")
    page.fill("#eval-path", "relative/path")
    for box in page.locator("input[name=method]").all():
        box.set_checked(box.get_attribute("value") in ("hog", "sic(hog)"))
    page.click("#eval-form button[type=submit]")
    expect(page.locator("#eval-form [data-form-error]")).to_contain_text("absolute path")
    page.fill("#eval-path", str(folder))
    page.click("#eval-form button[type=submit]")
    page.wait_for_url(re.compile(r"/ui/evaluations/\d+$"), timeout=60_000)
    check_results(page, ["hog", "sic(hog)"])
    # the page names the queries by their folder's name, never the server path (issue 22: no server paths
    # in client-visible text, an admin's included)
    expect(page.locator("main > p").nth(1)).to_contain_text("Queries: queries")
    assert str(folder) not in page.content()
    context.close()


def test_pages_send_security_headers_and_refuse_cross_site_sign_in(page, server):
    response = page.goto("/ui/maps")
    csp = response.headers["content-security-policy"]
    assert "script-src 'self'" in csp and "frame-ancestors 'none'" in csp
    assert response.headers["x-content-type-options"] == "nosniff"
    import httpx

    forged = httpx.post(f"{server.http_url}/ui/signin", data={"key": server.create_key("operator")},
                        headers={"origin": "https://evil.example"})
    assert forged.status_code == 403 and "set-cookie" not in forged.headers


def test_screenshots_and_accessibility_of_every_page(page, server, shots):
    pages = {"maps": "/ui/maps", "jobs": "/ui/jobs", "evaluations": "/ui/evaluations", "sessions": "/ui/sessions",
             "error": "/ui/jobs/999999"}
    if "train_job" in STATE:
        pages.update({"map": "/ui/maps/route", "job": f"/ui/jobs/{STATE['train_job']}",
                      "evaluation": f"/ui/evaluations/{STATE['evaluation']}"})
    report, minor = {}, {}
    for name, path in pages.items():
        page.goto(path)
        page.wait_for_load_state("networkidle")
        no_stack_trace(page)
        paths = screenshot(page, shots, f"page-{name}")
        assert all(p.stat().st_size > 2000 for p in paths)
        # nothing overflows the phone's width
        page.set_viewport_size({"width": 390, "height": 844})
        overflow = page.evaluate("document.documentElement.scrollWidth - document.documentElement.clientWidth")
        if AXE_JS.exists():  # at the phone's size (tables scroll inside their box there) and the desktop's
            report[f"{name}-phone"] = axe_violations(page)
            minor[f"{name}-phone"] = axe_violations(page, ("moderate", "minor"))
        page.set_viewport_size({"width": 1280, "height": 800})
        assert overflow <= 0, f"{path} scrolls sideways on a phone by {overflow}px"
        if AXE_JS.exists():
            report[name] = axe_violations(page)
            minor[name] = axe_violations(page, ("moderate", "minor"))
    if not AXE_JS.exists():
        pytest.skip(f"axe-core not installed at {AXE_JS} (npm install --prefix ~/.cache/vprloc-npm axe-core, "
                    "or set VPRLOC_AXE_JS); screenshots were taken")
    # the sign-in page too
    context = page.context.browser.new_context(base_url=server.http_url)
    anonymous = context.new_page()
    anonymous.goto("/ui/signin")
    report["signin"] = axe_violations(anonymous)
    context.close()
    print("axe serious/critical:", json.dumps(report, indent=1))
    print("axe moderate/minor (reported, not failed):", json.dumps({k: v for k, v in minor.items() if v}, indent=1))
    assert not any(report.values()), report


def test_keyboard_alone_reaches_navigation_and_forms(page):
    page.goto("/ui/maps")
    page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.textContent") == "Skip to content"
    page.keyboard.press("Enter")
    focused = []
    for _ in range(12):
        page.keyboard.press("Tab")
        focused.append(page.evaluate("document.activeElement.id || document.activeElement.textContent.trim()"))
    for expected in ("map-name", "map-files", "map-description", "Upload"):
        assert expected in focused, focused
    # the main navigation by keyboard
    page.goto("/ui/maps")
    for _ in range(3):
        page.keyboard.press("Tab")
    assert page.evaluate("document.activeElement.textContent") == "Maps"
    page.keyboard.press("Tab")
    page.keyboard.press("Enter")
    page.wait_for_url(re.compile(r"/ui/jobs"))


@pytest.mark.realdata
def test_corridor_reference_upload_train_and_evaluate(page, shots):
    corridor = SHARED_DATA / "corridor"
    if not (corridor / "reference").is_dir():
        pytest.skip(f"real data not available: {corridor} is missing (tests read ../shared/data in place)")
    references = sorted((corridor / "reference").glob("*.jpg"))
    queries = sorted((corridor / "query").glob("*.jpg"))
    upload_map(page, "corridor", references)  # the files are read in place
    expect(page.locator("#v1 .badge")).to_have_text("created")
    expect(page.locator("#v1 dl.facts dd").first).to_have_text(str(len(references)))
    start_training(page, 1, ("region_drosonet", "hog", "sad"), epochs=10)
    t0 = time.monotonic()
    wait_done(page, timeout_ms=600_000)
    print(f"corridor training through the dashboard: {time.monotonic() - t0:.1f} s")
    page.wait_for_selector("#job-result section")
    # the loss curve comes from the job's log tail until the job result records the loss itself
    print("corridor loss curve shown:", page.locator("#loss-plot").count() == 1)
    screenshot(page, shots, "corridor-job")
    methods = ["region_drosonet", "hog", "sad", "a_music(region_drosonet,hog,sad)"]
    start_evaluation(page, "corridor@1", queries, methods, ground_truth=corridor / "ground_truth.json")
    check_results(page, methods, timeout_ms=600_000)
    screenshot(page, shots, "corridor-evaluation")
    r1 = float(page.locator("#results-table tbody tr").nth(1).locator("td").first.inner_text())
    assert r1 > 0.5  # HOG on the corridor (VPR-Bench's figures are higher; this is a sanity floor)
