"""The browser viewer (``warpmag view``): its endpoints, its command, and the page in a real browser.

The run: 200 filings on a 20 x 15 mm plate in a uniform field tilted in the plate's plane (so
they turn to one direction the images can be checked against), with a small magnet under the
plate, 300 steps on the CPU, 4 frames. The browser tests drive headless Chromium (Debian's
``chromium`` and ``chromium-driver``, WebGL2 on the CPU through SwiftShader) with Selenium and
compare its screenshots with the offline renderer's image of the same frame and camera.
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import time
import urllib.error
import urllib.request
from pathlib import Path

import h5py
import numpy as np
import pytest

from warpmag.viewer.frames import Trajectory, decode_frame
from warpmag.viewer.server import offline_camera, start_in_thread

SCENE = """
[scene]
name = "viewer_test"
description = "A uniform field tilted in the plate's plane over a small plate, a magnet below"

[simulation]
dt = 5e-6
steps = 300
linear_drag = 200.0
angular_drag = 2000.0

[plate]
size = [0.02, 0.015]
thickness = 1.0e-3

[particles]
count = 200
magnetization = "soft"

[[particles.shapes]]
a = [0.35e-3, 0.5e-3]
b = 0.08e-3
c = 0.06e-3

[strew]
height = [0.06e-3, 0.15e-3]

[[sources]]
type = "uniform"
B = [0.04, 0.02, 0.0]

[[sources]]
type = "cuboid"
center = [0.0, 0.0, -0.004]
dimensions = [0.006, 0.003, 0.002]
polarization = [0.0, 0.0, 0.1]
"""

FIELD_ANGLE_DEG = float(np.degrees(np.arctan2(0.02, 0.04)))  # the uniform field's direction in the plate


@pytest.fixture(scope="session")
def run_dir(tmp_path_factory):
    import warpmag

    d = tmp_path_factory.mktemp("viewer")
    (d / "scene.toml").write_text(SCENE)
    scene = warpmag.load_scene(d / "scene.toml")
    out = d / "run"
    warpmag.Simulation(scene, particles=200, device="cpu", seed=1).run(steps=300, progress=False, out_dir=out, frames=3)
    return out


@pytest.fixture(scope="module")
def server(run_dir):
    srv, _ = start_in_thread(run_dir)
    yield srv
    srv.shutdown()
    srv.server_close()


def get(url):
    """(status, content type, body) of a GET, errors included."""
    try:
        with urllib.request.urlopen(url, timeout=30) as r:
            return r.status, r.headers.get("Content-Type"), r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers.get("Content-Type"), e.read()


def file_frame(path, k):
    with h5py.File(path, "r") as f:
        g = f["particles/filings"]
        return g["position/value"][k], g["orientation/value"][k], int(g["position/step"][k]), g["semi_axes"][()]


# --------------------------------------------------------------------------------------------
# Endpoints
# --------------------------------------------------------------------------------------------


def test_scene_endpoint(server, run_dir):
    from warpmag.render import scene_primitives

    status, ctype, body = get(server.url + "api/scene")
    assert status == 200 and ctype == "application/json"
    s = json.loads(body)
    scene, rscene, _ = Trajectory(run_dir).scene()
    assert s["name"] == "viewer_test" and s["frames"] == 4 and s["particles"] == 200
    assert s["plate"]["size"] == [0.02, 0.015]
    prims = scene_primitives(rscene)
    assert len(s["prims"]) == len(prims["kind"]) >= 2  # the plate and the magnet
    assert s["prims"][1]["pole"] == list(prims["pole"][1]) and np.linalg.norm(s["prims"][1]["pole"]) == pytest.approx(1.0)
    assert np.linalg.norm(s["light"]["direction"]) == pytest.approx(1.0)
    assert s["sources"] == ["uniform", "cuboid"]


def test_frame_endpoint_matches_the_file(server, run_dir):
    from warpmag.metrics import alignment_angles, inplane_angles

    scene, _, _ = Trajectory(run_dir).scene()
    traj = run_dir / "trajectory.h5"
    frames = {}
    for k in (0, 3):
        status, ctype, body = get(server.url + f"api/frame/{k}")
        assert status == 200 and ctype == "application/octet-stream"
        h, a = decode_frame(body)
        pos, quat, step, _ = file_frame(traj, k)
        assert h["frame"] == k and h["step"] == step and h["count"] == 200 and h["frames"] == 4
        assert np.array_equal(a["position"], pos)
        assert np.abs(a["orientation"].astype(np.float32) - quat).max() < 1e-3  # float16
        b = scene.field.field(pos.astype(np.float64))
        assert np.allclose(a["alignment"], alignment_angles(quat, b), atol=0.07)
        assert np.allclose(a["inplane"], inplane_angles(quat, b), atol=0.07)
        assert np.allclose(a["field"], np.linalg.norm(b, axis=1), rtol=1e-6)
        assert h["field_range"] == pytest.approx([a["field"].min(), a["field"].max()], rel=1e-6)
        with h5py.File(traj, "r") as f:  # the run's own metric of this frame
            i = list(f["observables/alignment_median_deg/step"][:]).index(step)
            assert h["metric"]["median_deg"] == pytest.approx(f["observables/alignment_median_deg/value"][i])
            assert h["metric"]["p90_deg"] == pytest.approx(f["observables/alignment_p90_deg/value"][i])
        frames[k] = a
    assert np.abs(frames[0]["position"] - frames[3]["position"]).max() > 1e-5  # the filings moved
    # float32 quaternions on request, and negative indices count from the end
    _, _, body = get(server.url + "api/frame/-1?quat=f32")
    h, a = decode_frame(body)
    assert h["frame"] == 3 and a["orientation"].dtype == np.float32
    assert np.array_equal(a["orientation"], file_frame(traj, 3)[1])


def test_axes_and_camera_endpoints(server, run_dir):
    from warpmag.render import Camera

    status, _, body = get(server.url + "api/axes")
    assert status == 200
    assert np.array_equal(np.frombuffer(body, np.float32).reshape(-1, 3), file_frame(run_dir / "trajectory.h5", 0)[3])
    _, rscene, _ = Trajectory(run_dir).scene()
    status, _, body = get(server.url + "api/camera?view=top&width=400&height=300")
    cam = json.loads(body)
    ref = Camera.top_down(rscene.bounds(), width=400, height=300)
    assert status == 200 and cam["ortho_height"] == pytest.approx(ref.ortho_height) and cam["fov_deg"] is None
    assert cam["position"] == pytest.approx(list(ref.position)) and (cam["width"], cam["height"]) == (400, 300)
    cam = json.loads(get(server.url + "api/camera?view=oblique&width=400")[2])
    assert cam["fov_deg"] == pytest.approx(30.0) and cam["height"] == 300


def test_field_lines_follow_the_applied_field(server, run_dir):
    status, _, body = get(server.url + "api/fieldlines")
    assert status == 200
    fl = json.loads(body)
    scene, _, _ = Trajectory(run_dir).scene()
    assert len(fl["lines"]) >= 5
    checked = 0
    for line in fl["lines"]:
        pts = np.asarray(line).reshape(-1, 2)
        assert np.all(np.abs(pts[:, 0]) <= 0.01 + 1e-9) and np.all(np.abs(pts[:, 1]) <= 0.0075 + 1e-9)
        seg = np.diff(pts, axis=0)
        mid = 0.5 * (pts[1:] + pts[:-1])
        b = scene.field.field(np.column_stack([mid, np.full(len(mid), fl["z"])]))[:, :2]
        cos = np.abs(np.einsum("ij,ij->i", seg, b)) / (np.linalg.norm(seg, axis=1) * np.linalg.norm(b, axis=1))
        assert np.median(cos) > 0.999
        checked += len(cos)
    assert checked > 500


def test_bad_requests_leave_the_server_up(server):
    for path, code, words in [
        ("api/frame/4", 404, ["frame 4", "4 frames"]),
        ("api/frame/-5", 404, ["frame -5"]),
        ("api/frame/abc", 400, ["'abc'", "not an integer"]),
        ("api/frame/1?quat=f64", 400, ["quat"]),
        ("api/camera?view=side", 400, ["view='side'"]),
        ("api/camera?width=0", 400, ["width=0"]),
        ("api/nothing", 404, ["'/api/nothing'"]),
        ("static/../frames.py", 404, ["no such"]),
    ]:
        status, ctype, body = get(server.url + path)
        assert status == code, path
        msg = json.loads(body)["error"]
        assert all(w in msg for w in words), msg
    assert get(server.url + "api/frames")[0] == 200


def test_missing_and_truncated_file(tmp_path, run_dir):
    path = tmp_path / "copy.h5"
    shutil.copy(run_dir / "trajectory.h5", path)
    good = path.read_bytes()
    srv, _ = start_in_thread(path)
    try:
        assert get(srv.url + "api/frame/1")[0] == 200
        path.write_bytes(good[: len(good) // 2])  # truncated
        for endpoint in ("api/frame/2", "api/frames"):
            status, _, body = get(srv.url + endpoint)
            assert status == 503
            msg = json.loads(body)["error"]
            assert str(path) in msg and "truncated" in msg
        path.unlink()
        status, _, body = get(srv.url + "api/frame/0")
        assert status == 503 and "no such file" in json.loads(body)["error"]
        path.write_bytes(good)  # back: the same server serves it again
        status, _, body = get(srv.url + "api/frame/2")
        assert status == 200 and decode_frame(body)[0]["frame"] == 2
    finally:
        srv.shutdown()
        srv.server_close()


WRITER = textwrap.dedent(
    """
    import sys
    import numpy as np
    from warpmag.io import Frame, Header
    from warpmag.io.h5md import WriterH5MD
    from warpmag.state import Snapshot
    n = 50
    rng = np.random.default_rng(0)
    axes = np.tile([4e-4, 1e-4, 1e-4], (n, 1)).astype(np.float32)
    w = WriterH5MD(sys.argv[1], Header(axes, open(sys.argv[2]).read(), {"seed": 0}))
    def frame(step):
        q = rng.normal(size=(n, 4)); q /= np.linalg.norm(q, axis=1, keepdims=True)
        pos = np.column_stack([rng.uniform(-5e-3, 5e-3, (n, 2)), np.full(n, 1e-4)])
        snap = Snapshot(positions=pos.astype(np.float32), orientations=q.astype(np.float32), moments=np.zeros((n, 3), np.float32),
                        velocities=np.zeros((n, 3), np.float32), angular_velocities=np.zeros((n, 3), np.float32),
                        semi_axes=axes, step=step, time=step * 1e-6)
        w.write_frame(Frame.from_snapshot(snap, w.frame_count))
        np.save(sys.argv[1] + f".{step}.npy", pos)
    frame(0)
    print("ready", flush=True)
    for line in sys.stdin:  # one more frame per line; the file stays open for writing meanwhile
        frame(int(line))
        print("ready", flush=True)
    """
)


def test_a_run_in_progress_shows_new_frames(tmp_path, run_dir):
    path = tmp_path / "live.h5"
    (tmp_path / "scene.toml").write_text(SCENE)
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    proc = subprocess.Popen([sys.executable, str(script), str(path), str(tmp_path / "scene.toml")], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        with pytest.raises(OSError):  # a locking reader is refused while the run holds the file
            h5py.File(path, "r")
        srv, _ = start_in_thread(path)
        try:
            assert json.loads(get(srv.url + "api/frames")[2])["frames"] == 1
            proc.stdin.write("100\n")
            proc.stdin.flush()
            assert proc.stdout.readline().strip() == "ready"
            assert json.loads(get(srv.url + "api/frames")[2])["frames"] == 2
            status, _, body = get(srv.url + "api/frame/1")
            h, a = decode_frame(body)
            assert status == 200 and h["step"] == 100
            assert np.array_equal(a["position"], np.load(str(path) + ".100.npy").astype(np.float32))
        finally:
            srv.shutdown()
            srv.server_close()
    finally:
        proc.stdin.close()
        proc.wait(timeout=30)


# --------------------------------------------------------------------------------------------
# The command
# --------------------------------------------------------------------------------------------


def test_view_command_bad_input(tmp_path, run_dir, capsys):
    from warpmag.cli import main

    cases = [
        ([str(tmp_path / "missing.h5")], "no such file"),
        ([str(tmp_path)], "holds no trajectory.h5"),
        ([str(run_dir / "checkpoint.h5")], "checkpoint"),
        ([str(run_dir), "--port", "70000"], "--port 70000"),
    ]
    (tmp_path / "junk.h5").write_bytes(b"not hdf5" * 100)
    cases.append(([str(tmp_path / "junk.h5")], "not a readable HDF5 file"))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        cases.append(([str(run_dir), "--port", str(s.getsockname()[1])], "already in use"))
        for argv, words in cases:
            assert main(["view", *argv, "--no-browser"]) == 2
            err = capsys.readouterr().err
            assert err.startswith("warpmag: error:") and words in err and "Traceback" not in err, err
            assert len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("inherited", ["default", "ignored"])
def test_view_command_serves_until_ctrl_c(run_dir, inherited):
    """Ctrl-C (SIGINT) stops the server, also where the process started with SIGINT ignored (a
    background job of a non-interactive shell inherits SIG_IGN, and Python then raises no
    KeyboardInterrupt unless the handler is put back)."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    sigint = signal.SIG_DFL if inherited == "default" else signal.SIG_IGN
    proc = subprocess.Popen(
        [sys.executable, "-m", "warpmag", "view", str(run_dir), "--port", "0", "--no-browser"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, preexec_fn=lambda: signal.signal(signal.SIGINT, sigint),
    )  # fmt: skip
    try:
        line = proc.stdout.readline()
        assert "127.0.0.1" in line and "4 frames of 200 filings" in line, line
        url = line.split(" at ")[1].split()[0]
        assert json.loads(get(url + "api/frames")[2]) == {"frames": 4, "particles": 200}
        assert b"<canvas" in get(url)[2]
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0 and "stopped" in out and "Traceback" not in err, err


# --------------------------------------------------------------------------------------------
# The page in a real browser
# --------------------------------------------------------------------------------------------

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")


@pytest.fixture(scope="module")
def browser():
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        pytest.skip("selenium is not installed (pip install -e '.[test]')")
    if not (CHROMIUM and CHROMEDRIVER):
        pytest.skip("no headless browser: install Debian's chromium and chromium-driver (.ci/run does)")
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader", "--window-size=1000,800", "--disable-dev-shm-usage"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    drv = webdriver.Chrome(options=opts, service=Service(CHROMEDRIVER))
    yield drv
    drv.quit()


W, H = 480, 360


def open_page(drv, url, timeout=30):
    drv.get(url)
    t0 = time.time()
    while time.time() - t0 < timeout:
        st = drv.execute_script("const V = window.warpmagViewer; return V ? {first: V.firstFrameMs, errors: V.errors, gl: V.glErrors} : null")
        if st and (st["first"] is not None or st["errors"]):
            assert not st["errors"] and not st["gl"], st
            return
        time.sleep(0.1)
    raise AssertionError(f"the page showed no frame within {timeout} s")


def snapshot(drv) -> np.ndarray:
    """The page's image. Where the browser took the WebGL context away (its GPU process restarted
    under a loaded CPU, once in the suite's CI runs), the page reloads itself with the same URL
    (test_browser_survives_a_lost_webgl_context): wait for that and take the image then."""
    from PIL import Image

    url = drv.execute_script("return window.warpmagViewer.snapshot()")
    t0 = time.time()
    while url is None and time.time() - t0 < 30:
        time.sleep(0.2)
        url = drv.execute_script("const V = window.warpmagViewer; return V && V.firstFrameMs !== null ? V.snapshot() : null")
    assert url is not None, "the WebGL context stayed lost for 30 s"
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB")).astype(np.int32)


def console_errors(drv) -> list[str]:
    """SEVERE console entries and WebGL errors (SwiftShader's performance notes are not errors)."""
    out = []
    for e in drv.get_log("browser"):
        m = e["message"]
        if e["level"] == "SEVERE" or "GL_INVALID" in m or "WebGL error" in m:
            out.append(m)
    return out


def offline(run_dir, frame, view, color="iron", particles=True):
    """The offline renderer's image (no shadows, one sample a pixel) and its exact filing ids."""
    from warpmag.render import Renderer, color_by_alignment, render_frame

    traj = Trajectory(run_dir)
    scene, rscene, _ = traj.scene()
    fr = traj.read_frame(frame)
    axes = traj.semi_axes()
    cam = offline_camera(rscene, view, W, H)
    colors = color_by_alignment(fr.orientations, scene.field.field(fr.positions.astype(np.float64))) if color == "alignment" else None
    pos, quat = (fr.positions, fr.orientations) if particles else (np.zeros((0, 3), np.float32), np.zeros((0, 4), np.float32))
    img = render_frame(pos, quat, axes[: len(pos)], rscene, cam, colors=colors, shadows=False, aa=1, device="cpu").astype(np.int32)
    ids = Renderer("cpu").visibility(fr.positions, fr.orientations, axes, cam).ids
    return img, ids


def filing_mask(img, empty):
    """Pixels where the filings change the image of the plate alone."""
    return np.abs(img - empty).sum(-1) > 40


def screen_orientation(mask) -> float:
    """Dominant direction [deg, image x right, y up, mod 180] of the mask's edges' tangent (structure tensor)."""
    m = mask.astype(np.float64)
    gy, gx = np.gradient(m)
    gy = -gy  # rows run down
    jxx, jyy, jxy = (gx * gx).sum(), (gy * gy).sum(), (gx * gy).sum()
    normal = 0.5 * np.degrees(np.arctan2(2 * jxy, jxx - jyy))
    return (normal + 90.0) % 180.0


def axial_diff(a, b) -> float:
    return abs((a - b + 90.0) % 180.0 - 90.0)


def page_and_offline_masks(drv, run_dir, frame, view):
    drv.execute_script("return window.warpmagViewer.setLayer('filings', true)")
    full = snapshot(drv)
    drv.execute_script("return window.warpmagViewer.setLayer('filings', false)")
    empty = snapshot(drv)
    drv.execute_script("return window.warpmagViewer.setLayer('filings', true)")
    off_full, ids = offline(run_dir, frame, view)
    off_empty, _ = offline(run_dir, frame, view, particles=False)
    return full, filing_mask(full, empty), off_full, filing_mask(off_full, off_empty), ids


@pytest.mark.parametrize("view, sprites", [("top", "quads"), ("top", "points"), ("oblique", "quads")])
def test_browser_image_matches_the_offline_renderer(browser, server, run_dir, view, sprites):
    open_page(browser, server.url + f"?width={W}&height={H}&view={view}&frame=3" + ("&points=1" if sprites == "points" else ""))
    full, mask, off_full, off_mask, ids = page_and_offline_masks(browser, run_dir, 3, view)
    assert full.shape == (H, W, 3)
    exact = ids >= 0
    # the offline image's filing pixels are its exact silhouettes (a check of the mask itself)
    assert (off_mask & exact).sum() / exact.sum() > 0.95 and (off_mask & ~exact).sum() / exact.sum() < 0.05
    cov, off_cov = mask.mean(), off_mask.mean()
    assert off_cov > 0.01
    assert abs(cov - off_cov) / off_cov < 0.03, (cov, off_cov)
    assert (mask & off_mask).sum() / (mask | off_mask).sum() > 0.9
    ang, off_ang = screen_orientation(mask), screen_orientation(off_mask)
    assert axial_diff(ang, off_ang) < 2.0, (ang, off_ang)
    if view == "top":  # seen from above, the filings lie along the field (image x = world x)
        assert axial_diff(ang, FIELD_ANGLE_DEG) < 10.0, ang
    # the whole image, plate and background included, is the offline one
    assert np.abs(full - off_full).mean() < 8.0
    assert console_errors(browser) == []


@pytest.mark.parametrize("view", ["top", "oblique"])
def test_browser_quads_and_texture_layout_do_not_change_the_image(browser, server, view):
    """The oriented quads (along the silhouette ellipse's axes) cover every pixel the axis-aligned
    rectangles do where the ray hits; the filings' data read from textures of any width."""
    base = server.url + f"?width={W}&height={H}&view={view}"
    open_page(browser, base + "&frame=3")
    oriented = snapshot(browser)
    open_page(browser, base + "&frame=3&quads=rect")
    rect = snapshot(browser)
    open_page(browser, base + "&frame=3&texshift=4")  # 16 texels wide: 12 full rows and 8 filings
    narrow = snapshot(browser)
    # the last frame, fetched as /api/frame/-1 before the scene's frame count is known
    open_page(browser, base)
    st = browser.execute_script("const V = window.warpmagViewer; return [V.shownFrame, V.timing]")
    last = snapshot(browser)
    assert st[0] == 3, st
    assert all(k in st[1] for k in ("scene", "shaders", "frame", "upload")), st
    changed = np.abs(oriented - rect).sum(-1) > 0
    assert changed.mean() < 1e-4, changed.sum()
    assert np.array_equal(oriented, narrow) and np.array_equal(oriented, last)
    assert console_errors(browser) == []


def test_browser_survives_a_lost_webgl_context(browser, server):
    """The browser may take the WebGL context away (a GPU-process restart: it happened under a
    loaded CPU in the suite); the page asks for it back and, restored, shows the same image."""
    url = server.url + f"?width={W}&height={H}&view=oblique&frame=2"
    open_page(browser, url)
    before = snapshot(browser)
    console_errors(browser)  # empties the log
    browser.execute_script(
        "const ext = document.getElementById('view').getContext('webgl2').getExtension('WEBGL_lose_context');"
        "ext.loseContext(); setTimeout(() => ext.restoreContext(), 300);"
    )
    t0 = time.time()
    st = None
    while time.time() - t0 < 30:
        st = browser.execute_script(
            "const V = window.warpmagViewer; return V ? [V.contextRestores, V.firstFrameMs, V.errors, V.shownFrame] : null"
        )
        if st and st[0] >= 1 and st[1] is not None:
            break
        time.sleep(0.1)
    browser.execute_script("sessionStorage.clear()")
    assert st and st[0] == 1 and st[1] is not None, st
    assert st[2] == [] and st[3] == 2, st
    assert np.array_equal(snapshot(browser), before)
    assert console_errors(browser) == []


def test_browser_timeline_and_alignment_colour(browser, server, run_dir):
    open_page(browser, server.url + f"?width={W}&height={H}&view=top&frame=3")
    last = snapshot(browser)
    # step back with the timeline slider, as a user does
    browser.execute_script("const t = document.getElementById('timeline'); t.value = '0'; t.dispatchEvent(new Event('input'));")
    t0 = time.time()
    while browser.execute_script("return window.warpmagViewer.shownFrame") != 0:
        assert time.time() - t0 < 20, "the slider did not show frame 0"
        time.sleep(0.05)
    label = browser.execute_script("return document.getElementById('framelabel').textContent")
    assert "frame 0" in label and "step 0" in label
    first = snapshot(browser)
    off_first, _ = offline(run_dir, 0, "top")
    off_last, _ = offline(run_dir, 3, "top")
    assert np.abs(first - off_first).mean() < 8.0
    changed = np.abs(first - last).sum(-1) > 40
    off_changed = np.abs(off_first - off_last).sum(-1) > 40
    assert off_changed.mean() > 0.02  # the data moved: the images differ ...
    assert (changed & off_changed).sum() / (changed | off_changed).sum() > 0.85  # ... where the data says
    metric = browser.execute_script("return document.getElementById('metric').textContent")
    assert "median" in metric and "p90" in metric

    # colour by alignment: a chosen filing has the offline renderer's colour
    browser.execute_script("window.warpmagViewer.setColor('alignment'); return window.warpmagViewer.setFrame(3)")
    while browser.execute_script("return window.warpmagViewer.shownFrame") != 3:
        time.sleep(0.05)
    img = snapshot(browser)
    off_img, ids = offline(run_dir, 3, "top", color="alignment")
    iron, _ = offline(run_dir, 3, "top")
    counts = np.bincount(ids[ids >= 0].ravel())
    checked = 0
    for pid in np.argsort(counts)[::-1][:5]:  # the five largest filings on screen
        sel = ids == pid
        want = np.median(off_img[sel], axis=0)
        got = np.median(img[sel], axis=0)
        assert np.abs(got - want).max() <= 12, (pid, got, want)
        assert np.abs(want - np.median(iron[sel], axis=0)).max() > 30  # the colour is not iron's
        checked += 1
    assert checked == 5
    legend = browser.execute_script("return document.getElementById('legend').hidden")
    assert legend is False
    assert console_errors(browser) == []
