"""The dashboard's trajectories in a real headless browser (Playwright driving Debian's chromium): a map made
from a real recording (corridor frames, ROS 2 bag with odometry) shows its places' trajectory on the map
page, and the sessions page shows live robots at their estimated positions on it, moving as their
answers arrive, without a reload. A map made from NavSatFix poses is drawn too; one without poses says so."""
from __future__ import annotations

import pytest

from service.config import Settings
from service.recordings import read_recording
from service.store import ModelsStore
from tests.support import shared_data
from tests.support.recordings import read_images, write_recording
from tests.support.server import RunningServer
from tests.support.web import AXE_JS, WEB_TEST_ENV, axe_violations, chromium, require_browser, screenshot, sign_in

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]

require_browser()

from playwright.sync_api import expect  # noqa: E402  (after the skip: Playwright may be absent)

N = 30
CAM = "/camera/image"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("web-trajectory")
    refs = read_images(shared_data("corridor", "reference"), N)
    queries = read_images(shared_data("corridor", "query"), N)
    store = ModelsStore(tmp / "data")
    hall = read_recording(write_recording(tmp / "hall", "ros2-sqlite3", refs, pose_topic="/odom"), CAM, "/odom")
    geo = read_recording(write_recording(tmp / "geo", "ros1", refs[:10], pose_topic="/fix", pose_kind="navsat"),
                         CAM, "/fix")
    for name, traversal, poses in (("hall", hall, hall.poses), ("street", geo, geo.poses), ("plain", hall, None)):
        info = store.create_version(name, traversal.images(), place_names=traversal.qualified_names(), poses=poses)
        store.train_version(name, info.version, techniques=("hog", "sad"))
    return tmp, hall, queries


@pytest.fixture(scope="module")
def server(recorded):
    tmp, _, _ = recorded
    with pytest.MonkeyPatch.context() as mp:
        for name, value in WEB_TEST_ENV.items():
            mp.setenv(name, value)
        with RunningServer(Settings(data_dir=tmp / "data", session_ttl_s=120, max_frame_age_ms=0)) as srv:
            yield srv


@pytest.fixture(scope="module")
def browser():
    with chromium() as b:
        yield b


@pytest.fixture
def page(browser, server):
    context = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=server.http_url)
    page = context.new_page()
    page.set_default_timeout(30_000)
    sign_in(page, server.create_key("operator"))
    yield page
    context.close()


@pytest.fixture(scope="module")
def shots(tmp_path_factory):
    folder = tmp_path_factory.mktemp("trajectory-screenshots")
    print(f"\ntrajectory screenshots: {folder}")
    return folder


def svg_xy(page, selector: str, x: float, y: float) -> tuple[float, float]:
    """Where the page's trajectory ``selector`` draws the world point (x, y), from its data-* projection."""
    d = page.eval_on_selector(selector, "svg => Object.assign({}, svg.dataset)")
    return float(d["ox"]) + float(d["k"]) * (x - float(d["minx"])), float(d["oy"]) + float(d["k"]) * (float(d["maxy"]) - y)


def test_the_map_page_plots_the_places_trajectory(page, shots):
    page.goto("/ui/maps/hall")
    svg = page.locator("#v1 svg[data-trajectory]")
    expect(svg).to_be_visible()
    assert svg.get_attribute("aria-label") == f"trajectory of the {N} places of map hall v1 (x, y in metres, frame map)"
    points = page.get_attribute("#v1 svg[data-trajectory] polyline.places", "points").split()
    assert len(points) == N
    # place i is 2i m along x: the line runs left to right, evenly
    xs = [float(p.split(",")[0]) for p in points]
    assert xs == sorted(xs) and xs[0] == pytest.approx(svg_xy(page, "#v1 svg[data-trajectory]", 0.0, 0.0)[0], abs=0.1)
    assert page.locator("#v1 dl.facts").inner_text().count("xyz in map") == 1
    screenshot(page, shots, "map-trajectory")
    page.goto("/ui/maps/street")
    expect(page.locator("#v1 svg[data-trajectory]")).to_have_attribute(
        "aria-label", "trajectory of the 10 places of map street v1 (latitude/longitude (east, north in metres))")
    page.goto("/ui/maps/plain")
    expect(page.locator("#v1")).to_contain_text("The places of v1 have no poses")
    assert page.locator("svg[data-trajectory]").count() == 0


def test_the_sessions_page_shows_live_robots_on_the_trajectory(page, server, recorded, shots):
    from service.client import LocalizationClient

    _, hall, queries = recorded
    page.goto("/ui/sessions")
    plot = "svg[data-trajectory][data-map='hall']"
    expect(page.locator(plot)).to_be_visible()  # the served version of a map with poses, before any robot
    assert page.locator(f"{plot} g.robot").count() == 0
    page.evaluate("window.__sameDocument = true")
    key = server.create_key("robot")
    with LocalizationClient(server.grpc_target, key) as client:
        with client.session("robot-a", "hall", method="single") as a, \
                client.session("robot-b", "hall", method="single") as b:
            answer_a = [a.localize(q) for q in queries[:3]][-1]
            answer_b = [b.localize(q) for q in queries[20:24]][-1]
            marker_a, marker_b = page.locator(f"{plot} g.robot[data-robot='robot-a']"), \
                page.locator(f"{plot} g.robot[data-robot='robot-b']")
            expect(marker_a).to_have_count(1, timeout=10_000)
            expect(marker_b).to_have_count(1, timeout=10_000)
            for marker, answer in ((marker_a, answer_a), (marker_b, answer_b)):
                x, y = svg_xy(page, plot, answer["pose"]["position"]["x"], answer["pose"]["position"]["y"])
                expect(marker.locator("circle")).to_have_attribute("cx", f"{x:.1f}")
                assert float(marker.locator("circle").get_attribute("cy")) == pytest.approx(y, abs=0.06)
            row = page.locator("#sessions-table tbody tr", has_text="robot-a")
            expect(row.locator("td").nth(9)).to_contain_text(" m in map")
            screenshot(page, shots, "sessions-trajectory")
            before = marker_a.locator("circle").get_attribute("cx")
            moved = [a.localize(q) for q in queries[12:16]][-1]  # robot-a drives on
            x, _ = svg_xy(page, plot, moved["pose"]["position"]["x"], moved["pose"]["position"]["y"])
            assert f"{x:.1f}" != before  # places 12..15 are 24..30 m along, places 0..2 at most 4 m
            expect(marker_a.locator("circle")).to_have_attribute("cx", f"{x:.1f}", timeout=10_000)
            assert page.evaluate("window.__sameDocument === true")  # moved live, not by a reload
            if AXE_JS.exists():
                assert axe_violations(page) == []
