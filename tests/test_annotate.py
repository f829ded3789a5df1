"""The flood annotation: the library function, the server API and the browser page end to end."""

import contextlib
import json
import shutil
import threading
import urllib.request

import numpy as np
import pytest

from pcground import io, sim
from pcground.annotate import flood
from pcground.annotate_server import AnnotationSession, make_server


def _ring(z, n=200):
    az = np.linspace(-np.pi, np.pi, n, endpoint=False)
    xyz = np.c_[10 * np.cos(az), 10 * np.sin(az), z]
    return np.c_[xyz, np.zeros(n), np.zeros(n)].astype(np.float32)  # one ring, ring id 0


def test_flood_stops_at_height_steps():
    z = np.full(200, -1.7)
    z[50:60] += 0.10  # a 10 cm curb: step > t1
    lab = flood(_ring(z), [10])
    assert lab.sum() == 190 and not lab[50:60].any()


def test_flood_stops_at_drift_from_seed():
    z = -1.7 + 0.0019 * np.arange(200)  # gentle ramp: each step 1.9 mm < t1
    lab = flood(_ring(z), [0])
    # forward: stops once more than t2 = 7 cm above the seed (index 37 is 7.03 cm above),
    # backward (wrapping to index 199 at +0.378 m): stops immediately
    assert lab[:37].all() and not lab[37:].any()
    lab = flood(_ring(z), [0], t2=1.0)
    assert lab.all()  # forward the whole ramp is reachable in small steps
    lab = flood(_ring(z), [199], t2=1.0)
    assert lab.all()  # and backward from the top end, while forward the seam step stops it


def test_flood_gap_modes_and_existing_labels():
    pts = _ring(np.full(200, -1.7))
    pts[100:, 0] += 5.0  # a 3-D jump at index 100 (and back at the seam)
    lab = flood(pts, [10], max_gap=1.0)
    assert lab[:100].all() and not lab[100:].any()
    removed = flood(pts, [20], mode="remove", labels=lab, t2=1.0)
    assert not removed[:100].any()
    pre = np.zeros(200, np.int8)
    pre[30] = 1  # already labelled: the flood stops there
    lab = flood(pts, [10], labels=pre)
    assert lab[10:31].all() and not lab[31:100].any() and pre.sum() == 1  # input untouched
    with pytest.raises(ValueError, match="seed indices"):
        flood(pts, [500])
    with pytest.raises(ValueError, match="mode"):
        flood(pts, [1], mode="paint")


def test_flood_on_simulated_scan_any_sensor():
    for sensor in ("HDL-64E", "VLP-16"):
        cloud, ground = sim.scan(sim.scenes.urban(seed=8), sensor=sensor, seed=8)
        seeds = np.flatnonzero(ground)[::300]
        lab = flood(cloud, seeds)
        got = lab.astype(bool)
        assert got.sum() > 10 * len(seeds)
        assert (got & ground).sum() / got.sum() > 0.98


@contextlib.contextmanager
def _serve(tmp_path, scene):
    cloud, ground = sim.scan(scene, seed=12)
    src = tmp_path / "frame.bin"
    io.write_kitti_bin(src, cloud.to_numpy(("intensity",)))
    session = AnnotationSession(src, tmp_path / "labels.npy")
    server = make_server(session)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/", session, ground, tmp_path
    finally:
        server.shutdown()
        server.server_close()


@pytest.fixture
def served(tmp_path):
    with _serve(tmp_path, sim.scenes.urban(seed=12)) as s:
        yield s


@pytest.fixture
def served_flat(tmp_path):
    """A plane with a wall 12 m ahead: the road ahead of the sensor is clear for painting."""
    with _serve(tmp_path, sim.scenes.flat(objects=True)) as s:
        yield s


def _token(base):
    page = urllib.request.urlopen(base).read().decode()
    return page.split('name="pcground-token" content="', 1)[1].split('"', 1)[0]


def _post(url, body):
    base = url.split("api/", 1)[0]
    req = urllib.request.Request(url, data=json.dumps(body).encode(),
                                 headers={"Content-Type": "application/json",
                                          "X-Pcground-Token": _token(base)})
    return urllib.request.urlopen(req).read()


def test_server_api(served):
    url, session, ground, tmp = served
    meta = json.load(urllib.request.urlopen(url + "api/meta"))
    assert meta["n"] == len(ground) and meta["n_rings"] == 64
    pts = np.frombuffer(urllib.request.urlopen(url + "api/points").read(), "<f4")
    assert pts.size == 4 * len(ground)
    seeds = [int(i) for i in np.flatnonzero(ground)[::800]]
    lab = np.frombuffer(_post(url + "api/flood", {"seeds": seeds, "mode": "add"}), np.int8)
    assert lab.sum() > 1000
    back = np.frombuffer(_post(url + "api/undo", {}), np.int8)
    assert back.sum() == 0
    _post(url + "api/flood", {"seeds": seeds, "mode": "add"})
    saved = json.loads(_post(url + "api/save", {}))
    assert np.load(saved["path"]).sum() == saved["ground"] > 1000
    with pytest.raises(urllib.error.HTTPError) as err:
        _post(url + "api/flood", {"mode": "add"})
    assert err.value.code == 400


def test_session_refuses_to_overwrite_inputs(tmp_path):
    cloud, _ = sim.scan(sim.scenes.flat(), seed=0)
    src = tmp_path / "f.bin"
    io.write_kitti_bin(src, cloud.to_numpy(("intensity",)))
    with pytest.raises(ValueError, match="overwrite the input"):
        AnnotationSession(src, src)
    lab = tmp_path / "l.npy"
    np.save(lab, np.zeros(len(cloud), np.int8))
    with pytest.raises(ValueError, match="overwrite the input"):
        AnnotationSession(src, lab, labels=lab)
    s = AnnotationSession(src, tmp_path / "out.npy", labels=lab)
    assert s.labels.shape == (len(cloud),)


def _chrome(tmp_path):
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if not chromium or not driver:
        pytest.skip("headless Chromium not installed (apt-get install chromium chromium-driver)")
    webdriver = pytest.importorskip("selenium.webdriver")
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = chromium
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--window-size=1200,900",
                 f"--user-data-dir={tmp_path / 'chrome-profile'}"):
        opts.add_argument(flag)
    return webdriver.Chrome(service=Service(driver), options=opts)


def _open_app(drv, url, tries: int = 3, wait_s: float = 15.0) -> None:
    """Load the page until its app has loaded the scan. Once, on a fresh CI machine, the
    first load left ``window.app`` undefined (app.js not run: the script request of a
    just-started Chromium went unanswered); a reload is what a person would do."""
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.support.ui import WebDriverWait

    for _ in range(tries):
        drv.get(url)
        try:
            WebDriverWait(drv, wait_s).until(
                lambda d: d.execute_script("return !!(window.app && window.app.ready)"))
            return
        except TimeoutException:
            continue
    raise AssertionError(f"the annotation page never became ready after {tries} loads: "
                         f"{drv.page_source[:400]!r}")


def test_browser_paint_flood_undo_save(served_flat, tmp_path):
    url, session, ground, tmp = served_flat
    drv = _chrome(tmp_path)
    try:
        from selenium.webdriver.common.action_chains import ActionChains
        from selenium.webdriver.common.by import By
        from selenium.webdriver.support.ui import WebDriverWait

        _open_app(drv, url)
        canvas = drv.find_element(By.ID, "bev")
        w, h = canvas.size["width"], canvas.size["height"]
        # the road 7-9 m ahead of the sensor: screen y = H/2 - 8 px/m * x
        ActionChains(drv).move_to_element_with_offset(canvas, -40, -60).click_and_hold() \
            .move_by_offset(40, 0).move_by_offset(40, 0).release().perform()
        n_seeds = drv.execute_script("return window.app.seeds.size")
        assert n_seeds > 5
        drv.find_element(By.ID, "flood").click()
        WebDriverWait(drv, 10).until(
            lambda d: d.execute_script("return window.app.labels.reduce((a, v) => a + v, 0)") > 0)
        flooded = drv.execute_script("return window.app.labels.reduce((a, v) => a + v, 0)")
        assert flooded > 2 * n_seeds  # the flood spreads beyond the painted seeds
        drv.find_element(By.ID, "undo").click()
        WebDriverWait(drv, 10).until(
            lambda d: d.execute_script("return window.app.labels.reduce((a, v) => a + v, 0)")
            == 0)
        # paint again (remove mode does nothing on unlabelled points), flood in add mode, save
        ActionChains(drv).move_to_element_with_offset(canvas, -40, -60).click_and_hold() \
            .move_by_offset(80, 0).release().perform()
        drv.find_element(By.ID, "flood").click()
        WebDriverWait(drv, 10).until(
            lambda d: d.execute_script("return window.app.labels.reduce((a, v) => a + v, 0)") > 0)
        drv.find_element(By.ID, "save").click()
        WebDriverWait(drv, 10).until(lambda d: d.execute_script("return window.app.lastSaved"))
        assert w > 0 and h > 0
    finally:
        drv.quit()
    saved = np.load(tmp / "labels.npy")
    assert saved.shape == ground.shape and saved.sum() > 500
    got = saved.astype(bool)
    assert (got & ground).sum() / got.sum() > 0.99  # the flooded points are ground
    assert not got[~ground].any()  # the wall 12 m ahead is never flooded
