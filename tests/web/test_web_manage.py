"""The dashboard's delete buttons, tab icon, navigation label, phone-width results and smoothed ETA, in
Debian's chromium (Playwright) against a real server with a real executor and a real robot session.

Screenshots of the delete flow and of a job in progress go to ``VPRLOC_SCREENS`` (default: a pytest
tmp folder, printed with ``-s``).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import httpx
import pytest

from service.client import LocalizationClient
from service.config import Settings
from tests.support.api import as_parts, route, train, upload, wait_job
from tests.support.server import RunningServer
from tests.support.web import AXE_JS, WEB_TEST_ENV, axe_violations, chromium, require_browser, sign_in

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

require_browser()

from playwright.sync_api import expect  # noqa: E402  (after the skip: Playwright may be absent)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        for name, value in WEB_TEST_ENV.items():
            mp.setenv(name, value)
        with RunningServer(Settings(data_dir=tmp_path_factory.mktemp("web-manage-data"))) as srv:
            yield srv


@pytest.fixture(scope="module")
def shots(tmp_path_factory) -> Path:
    folder = Path(os.environ.get("VPRLOC_SCREENS") or tmp_path_factory.mktemp("web-manage-screens"))
    folder.mkdir(parents=True, exist_ok=True)
    print(f"\ndashboard screenshots: {folder}")
    return folder


@pytest.fixture(scope="module")
def operator(server) -> tuple[str, httpx.Client]:
    key = server.create_key("operator")
    return key, httpx.Client(base_url=server.http_url, headers={"authorization": f"Bearer {key}"}, timeout=60)


@pytest.fixture(scope="module")
def browser():
    with chromium() as b:
        yield b


@pytest.fixture
def page(browser, server, operator):
    context = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=server.http_url)
    page = context.new_page()
    page.set_default_timeout(30_000)
    failed: list[str] = []
    page.on("response", lambda r: failed.append(f"{r.status} {r.url}") if r.status >= 400 else None)
    sign_in(page, operator[0])
    page.failed_responses = failed
    yield page
    context.close()


def _confirm_delete(page, box: str) -> None:
    """Click the delete button in ``box``, check the in-page confirmation, say yes."""
    page.click(f"{box} [data-delete-ask]")
    expect(page.locator(f"{box} [data-delete-confirm]")).to_be_visible()
    expect(page.locator(f"{box} [data-delete-ask]")).to_be_hidden()
    page.click(f"{box} [data-delete-yes]")


def test_favicon_and_the_jobs_label(page, server):
    icon = httpx.get(server.http_url + "/favicon.ico")
    assert icon.status_code == 200 and icon.headers["content-type"].startswith("image/svg+xml")
    page.goto("/ui/jobs")
    expect(page.locator("nav [aria-current=page]")).to_have_text("Jobs")
    expect(page.locator("h1")).to_have_text("Jobs")
    assert page.title().startswith("Jobs")
    for path in ("/ui/maps", "/ui/evaluations", "/ui/sessions"):
        page.goto(path)
    assert page.failed_responses == []  # no 404 for /favicon.ico (nor anything else) on any page


def test_an_extend_job_shows_as_one_with_the_version_it_grows(page, operator, shots):
    _, http = operator
    ref_files, _, _, _ = route(14)
    upload(http, "grow", ref_files[:8])
    assert wait_job(http, train(http, "grow", techniques=["sad"], params={})["id"])[0]["status"] == "succeeded"
    response = http.post("/api/v1/maps/grow/versions", files=as_parts(ref_files[8:]), data={"extends": "1"})
    assert response.status_code == 201, response.text
    job = train(http, "grow", version=2, techniques=["sad"], params={})
    assert job["params"]["extends"] == 1
    assert wait_job(http, job["id"])[0]["status"] == "succeeded"
    page.goto("/ui/jobs")
    expect(page.locator(f"[data-job-row='{job['id']}'] td").nth(1)).to_have_text("extend")
    page.goto(f"/ui/jobs/{job['id']}")
    expect(page.locator("h1")).to_contain_text(f"Extend job #{job['id']}")
    expect(page.locator("main")).to_contain_text("extends v1")
    page.screenshot(path=str(shots / "extend-job.png"), full_page=True)
    page.goto("/ui/maps/grow")
    expect(page.locator("#v2 .facts")).to_contain_text("Extends")
    expect(page.locator("#v2 .facts")).to_contain_text("14")
    expect(page.locator("#v1 .facts")).not_to_contain_text("Extends")


def test_delete_map_versions_refused_while_a_robot_streams(page, server, operator, shots):
    key, http = operator
    ref_files, query_files, _, _ = route(20)
    upload(http, "yard", ref_files)
    assert wait_job(http, train(http, "yard", techniques=["hog"], params={})["id"])[0]["status"] == "succeeded"
    upload(http, "yard", ref_files)  # v2: created, never trained
    robot = server.create_key("robot")
    with LocalizationClient(server.grpc_target, robot) as grpc_client, grpc_client.session("r7", "yard") as stream:
        assert "error" not in stream.localize(query_files[0][1])
        page.goto("/ui/maps/yard")
        # "keep it" closes the confirmation without deleting
        page.click("#v1 [data-delete-ask]")
        page.screenshot(path=str(shots / "delete-1-confirm.png"), full_page=True)
        page.click("#v1 [data-delete-no]")
        expect(page.locator("#v1 [data-delete-confirm]")).to_be_hidden()
        # in use: refused, with the API's reason
        _confirm_delete(page, "#v1")
        error = page.locator("#v1 [data-delete-error]")
        expect(error).to_be_visible()
        expect(error).to_contain_text("serves 1 live session(s) (robot r7)")
        page.screenshot(path=str(shots / "delete-2-refused.png"), full_page=True)
        if AXE_JS.exists():  # the refusal and the buttons keep the page accessible (axe-core where installed)
            assert axe_violations(page) == []
        _confirm_delete(page, "main > .delete")  # the whole map: refused for the same reason
        expect(page.locator("main > .delete [data-delete-error]")).to_contain_text("live session")
        # v2 serves nobody: deleted, the page reloads without it
        _confirm_delete(page, "#v2")
        page.wait_for_url(re.compile(r"/ui/maps/yard$"))
        expect(page.locator("#v2")).to_have_count(0)
        expect(page.locator("#v1")).to_have_count(1)
        page.screenshot(path=str(shots / "delete-3-deleted.png"), full_page=True)
    assert [v["version"] for v in http.get("/api/v1/maps/yard").json()["versions"]] == [1]


def test_delete_jobs_and_evaluations_and_a_job_in_progress(page, operator, shots):
    _, http = operator
    ref_files, query_files, _, _ = route(20)
    upload(http, "lane", ref_files)
    job = train(http, "lane", techniques=["region_drosonet"],
                params={"region_drosonet": {"epochs": 100000, "batch_size": 16}})
    page.goto(f"/ui/jobs/{job['id']}")
    expect(page.locator("#job-live [data-field=status]")).to_have_text("running", timeout=120_000)
    expect(page.locator("#job-live [data-field=eta]")).to_contain_text("about", timeout=60_000)
    page.screenshot(path=str(shots / "job-in-progress.png"), full_page=True)
    _confirm_delete(page, "#job-live")  # a running job: refused, the reason says what to do
    expect(page.locator("#job-live [data-delete-error]")).to_contain_text("is running; cancel it first")
    page.click("#job-live [data-cancel]")
    expect(page.locator("#job-live [data-field=status]")).to_have_text("cancelled", timeout=120_000)
    _confirm_delete(page, "#job-live")
    page.wait_for_url(re.compile(r"/ui/jobs$"))
    expect(page.locator(f"tr[data-job-row='{job['id']}']")).to_have_count(0)
    assert http.get(f"/api/v1/jobs/{job['id']}").status_code == 404
    # an evaluation, with its results, at phone width, then deleted
    upload(http, "lane", ref_files)
    trained = train(http, "lane", 2, techniques=["hog", "sad"], params={})
    assert wait_job(http, trained["id"])[0]["status"] == "succeeded"
    response = http.post("/api/v1/evaluations", data={"map": "lane", "methods": "hog,sad,sic(hog),music(hog,sad)",
                                                        "tolerance": "1"},
                         files=[("files", (name, data, "image/png")) for name, data in query_files])
    evaluation = response.json()["job"]["id"]
    assert wait_job(http, evaluation)[0]["status"] == "succeeded"
    page.set_viewport_size({"width": 390, "height": 844})
    page.goto(f"/ui/evaluations/{evaluation}")
    wrap = page.locator("#results-table")
    expect(wrap).to_be_visible()
    # every value is on screen at phone width: no sideways scrolling, each labelled
    assert page.evaluate("document.documentElement.scrollWidth") <= 390
    assert page.evaluate("document.querySelector('.table-wrap').scrollWidth <= "
                         "document.querySelector('.table-wrap').clientWidth")
    cell = page.locator("#results-table tbody tr").first.locator("td").first
    expect(cell).to_be_visible()
    assert cell.get_attribute("data-label") == "R@1"
    page.screenshot(path=str(shots / "evaluation-phone.png"), full_page=True)
    page.set_viewport_size({"width": 1280, "height": 800})
    _confirm_delete(page, "#job-live")
    page.wait_for_url(re.compile(r"/ui/evaluations$"))
    assert http.get(f"/api/v1/evaluations/{evaluation}").status_code == 404


def test_the_eta_counts_down_without_jumping(page):
    """The raw estimate of a run whose early stages are fast jumps (6 min -> 3 min -> 2 min); the shown
    one moves by at most a tenth of itself plus 2 s per update, beyond the time that passed."""
    page.goto("/ui/jobs")
    reports = [(0.03, 2.0), (0.04, 3.0), (0.10, 4.0), (0.11, 5.0), (0.25, 6.0), (0.26, 7.0), (0.27, 8.0),
               (0.28, 9.0)]
    shown = page.evaluate("""(reports) => { const eta = window.vprlocMakeEta();
        return reports.map(([p, t]) => eta({progress: p, run_seconds: t})); }""", reports)
    raw = [t * (1 - p) / p for p, t in reports]
    assert max(raw[:3]) / min(raw[:3]) >= 2  # the raw estimate does jump
    for (previous, now), (_, t0), (_, t1) in zip(zip(shown, shown[1:]), reports, reports[1:]):
        expected = previous - (t1 - t0)
        assert abs(now - expected) <= 0.1 * expected + 2 + 1e-9, (previous, now)
