"""The viewer's local web server (standard library ``http.server``, one thread per request).

Endpoints (all GET):

=========================  ====================================================================
``/``                      the page (``static/index.html``)
``/static/NAME``           the page's script, style and shaders (package data, nothing fetched
                           from elsewhere)
``/api/scene``             JSON: scene name, plate, sources, their drawn primitives (the offline
                           renderer's ``scene_primitives``), light and materials, counts, bounds
``/api/frames``            JSON: frame and particle counts (polled: a run in progress grows)
``/api/axes``              binary: semi-axes, float32 (N, 3) [m] (fixed over a run)
``/api/frame/K``           binary frame K (``frames.FRAME_MAGIC``); ``?quat=f32`` for float32
                           quaternions (default float16); negative K counts from the end
``/api/fieldlines``        JSON: field lines of the applied field in the plate's plane
``/api/camera``            JSON: the offline renderer's camera, ``?view=top|oblique&width=W&height=H``
=========================  ====================================================================

Bad requests get a JSON ``{"error": message}`` with 400 (a malformed value), 404 (an unknown
path, a frame out of range) or 503 (the file cannot be read now: missing, truncated, damaged or
mid-write); the server stays up for the other requests. It listens on 127.0.0.1 unless given
another host.
"""

from __future__ import annotations

import inspect
import json
import mimetypes
import sys
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np

from .frames import FrameRangeError, Trajectory, TrajectoryUnavailable, ViewerError

STATIC_DIR = Path(__file__).resolve().parent / "static"

# The offline renderer's light (``Renderer.render``: its light_dir default and the LightParams it
# fills in); the page shades with these so its image matches ``warpmag render --no-shadows``.
LIGHT = {
    "color": [2.3, 2.2, 2.05],
    "sky": [0.30, 0.31, 0.34],
    "ground": [0.10, 0.10, 0.10],
    "background": [0.05, 0.055, 0.06],
}


def _light_direction() -> list[float]:
    from warpmag.render.renderer import Renderer

    d = np.asarray(inspect.signature(Renderer.render).parameters["light_dir"].default, np.float64)
    return (d / np.linalg.norm(d)).tolist()


def _camera_json(cam) -> dict:
    return {
        "position": [float(v) for v in cam.position],
        "target": [float(v) for v in cam.target],
        "up": [float(v) for v in cam.up],
        "fov_deg": None if cam.fov_deg is None else float(cam.fov_deg),
        "ortho_height": None if cam.ortho_height is None else float(cam.ortho_height),
        "width": int(cam.width),
        "height": int(cam.height),
    }


def offline_camera(rscene, view: str = "top", width: int = 960, height: int | None = None):
    """The camera ``warpmag render --camera VIEW`` uses for this scene and image size."""
    from warpmag.render import Camera

    bounds = rscene.bounds()
    if view == "top":
        return Camera.top_down(bounds, width=width, height=height)
    if view == "oblique":
        return Camera.oblique(bounds, width=width, height=height or (3 * width) // 4)
    raise ViewerError(f"view={view!r}: allowed top, oblique")


class ViewerState:
    """What the handlers share: the trajectory and the scene's JSON (built once)."""

    def __init__(self, trajectory: Trajectory):
        self.traj = trajectory
        self._scene_json = None
        self._lock = threading.Lock()

    def scene_json(self) -> dict:
        with self._lock:
            if self._scene_json is not None:
                info = self.traj.info()
                return {**self._scene_json, **info}
        from warpmag.render.renderer import COPPER_MATERIAL, IRON_COLOR, IRON_MATERIAL, COLORMAPS, scene_primitives

        scene, rscene, _ = self.traj.scene()
        info = self.traj.info()
        prims = scene_primitives(rscene)
        lo, hi = rscene.bounds(include_sources=True)
        out = {
            "name": scene.name,
            "description": scene.scene.description,
            "file": str(self.traj.path),
            "plate": {"z": rscene.plate_z, "size": list(rscene.plate_size), "thickness": rscene.plate_thickness},
            "sources": [str(getattr(s, "type", "")) for s in scene.sources],
            "prims": [
                {"kind": prims["kind"][i], "center": prims["center"][i], "quat": prims["quat"][i], "size": prims["size"][i],
                 "pole": prims["pole"][i], "color": prims["color"][i], "material": prims["material"][i]}
                for i in range(len(prims["kind"]))
            ],  # fmt: skip
            "bounds": [lo.tolist(), hi.tolist()],
            "light": {**LIGHT, "direction": _light_direction()},
            "iron": {"color": list(IRON_COLOR), "material": list(IRON_MATERIAL)},
            "copper_material": list(COPPER_MATERIAL),
            "colormap": COLORMAPS["viridis"].tolist(),
            "has_field": bool(len(scene.sources)),
        }
        with self._lock:
            self._scene_json = out
        return {**out, **info}

    def prepare(self) -> None:
        """Build what the page asks for first (the scene's JSON, the last frame's encoding), so
        that the first page load finds them ready; failures are left for the requests to report."""
        try:
            self.scene_json()
            if self.traj.frame_count() > 0:
                self.traj.encoded_frame(-1)
        except Exception:
            pass


def _plain(v):
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


class _Handler(BaseHTTPRequestHandler):
    server_version = "warpmag-viewer"
    protocol_version = "HTTP/1.1"

    # quiet: one line per failed request on stderr, none for the ordinary ones
    def log_message(self, fmt, *args):
        if getattr(self.server, "verbose", False):
            sys.stderr.write("warpmag view: " + (fmt % args) + "\n")

    def _send(self, status: int, body: bytes, ctype: str, cache: str = "no-store"):
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", cache)
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, obj, status: int = 200):
        self._send(status, json.dumps(obj, allow_nan=False).encode("utf-8"), "application/json")

    def _error(self, status: int, message: str):
        if status >= 500 or getattr(self.server, "verbose", False):
            sys.stderr.write(f"warpmag view: {self.path}: {message}\n")
        self._json({"error": message, "status": status}, status)

    def do_HEAD(self):
        self.do_GET()

    def do_GET(self):
        url = urlsplit(self.path)
        path = url.path
        query = {k: v[-1] for k, v in parse_qs(url.query).items()}
        state: ViewerState = self.server.state
        try:
            if path in ("/", "/index.html"):
                return self._static("index.html")
            if path.startswith("/static/"):
                return self._static(path[len("/static/") :])
            if path == "/api/scene":
                return self._json(state.scene_json())
            if path == "/api/frames":
                return self._json(state.traj.info())
            if path == "/api/axes":
                return self._send(200, state.traj.semi_axes().tobytes(), "application/octet-stream")
            if path.startswith("/api/frame/"):
                text = path[len("/api/frame/") :]
                try:
                    k = int(text)
                except ValueError:
                    return self._error(400, f"frame '{text}': not an integer (use /api/frame/K, K = 0 .. frames-1, or negative from the end)")
                quat = query.get("quat", "f16")
                if quat not in ("f16", "f32"):
                    return self._error(400, f"quat={quat!r}: allowed f16, f32")
                return self._send(200, state.traj.encoded_frame(k, quat), "application/octet-stream")
            if path == "/api/fieldlines":
                return self._json(state.traj.field_lines())
            if path == "/api/camera":
                return self._camera(query)
            return self._error(404, f"'{path}': no such page or endpoint (see /api/scene, /api/frames, /api/frame/K, /api/fieldlines, /api/camera)")
        except FrameRangeError as exc:
            return self._error(404, str(exc))
        except TrajectoryUnavailable as exc:
            return self._error(503, str(exc))
        except ViewerError as exc:
            return self._error(400, str(exc))
        except (BrokenPipeError, ConnectionResetError):
            return None
        except Exception as exc:  # an internal error: the request fails, the server stays up
            return self._error(500, f"internal error: {type(exc).__name__}: {exc}")

    def _camera(self, query):
        _, rscene, _ = self.server.state.traj.scene()
        view = query.get("view", "top")
        vals = {}
        for key in ("width", "height"):
            if key in query:
                try:
                    vals[key] = int(query[key])
                except ValueError:
                    return self._error(400, f"{key}={query[key]!r}: not an integer")
                if not 1 <= vals[key] <= 16384:
                    return self._error(400, f"{key}={vals[key]}: must lie in 1..16384")
        cam = offline_camera(rscene, view, vals.get("width", 960), vals.get("height"))
        return self._json(_camera_json(cam))

    def _static(self, name: str):
        root = STATIC_DIR
        target = (root / name).resolve()
        if root not in target.parents or not target.is_file():
            return self._error(404, f"'/static/{name}': no such file")
        ctype = {".js": "text/javascript", ".glsl": "text/plain", ".html": "text/html", ".css": "text/css"}.get(
            target.suffix, mimetypes.guess_type(target.name)[0] or "application/octet-stream"
        )
        return self._send(200, target.read_bytes(), ctype + ("; charset=utf-8" if ctype.startswith("text/") else ""))


class ViewerServer(ThreadingHTTPServer):
    """``ThreadingHTTPServer`` serving one trajectory; ``url`` is where the page is."""

    daemon_threads = True
    allow_reuse_address = False  # a port in use is reported, not shared

    def __init__(self, trajectory, host: str = "127.0.0.1", port: int = 8765, verbose: bool = False, prepare: bool = False):
        traj = trajectory if isinstance(trajectory, Trajectory) else Trajectory(trajectory)
        self.state = ViewerState(traj)
        self.verbose = verbose
        super().__init__((host, port), _Handler)
        # prepare: while the browser starts, the scene's JSON and the last frame (ViewerState.prepare;
        # off by default: the thread reads the file while the caller may open it with HDF5 locking)
        self.preparing = None
        if prepare:
            self.preparing = threading.Thread(target=self.state.prepare, name="warpmag-viewer-prepare", daemon=True)
            self.preparing.start()

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        shown = f"[{host}]" if ":" in host else host
        return f"http://{shown}:{port}/"


def start_in_thread(trajectory, host: str = "127.0.0.1", port: int = 0) -> tuple[ViewerServer, threading.Thread]:
    """A server running in a daemon thread (for tests and notebooks); stop with ``server.shutdown()``."""
    srv = ViewerServer(trajectory, host, port)
    th = threading.Thread(target=srv.serve_forever, name="warpmag-viewer", daemon=True)
    th.start()
    return srv, th


def _interrupt(*_):
    raise KeyboardInterrupt


def serve(path, host: str = "127.0.0.1", port: int = 8765, open_browser: bool = True, verbose: bool = False) -> int:
    """``warpmag view``: check the trajectory, listen, open the page, serve until Ctrl-C.

    Raises ``ViewerError`` (one message naming the file, host or port) for a file that is not a
    readable warpmag trajectory, a port out of range or already in use, or a host that cannot be
    listened on; returns 0 after Ctrl-C.
    """
    import errno
    import signal

    if not 0 <= int(port) <= 65535:
        raise ViewerError(f"--port {port}: must lie in 0..65535 (0 picks a free one)")
    traj = Trajectory(path)
    info = traj.info()
    traj.scene()
    try:
        srv = ViewerServer(traj, host, int(port), verbose=verbose, prepare=True)
    except OSError as exc:
        if exc.errno == errno.EADDRINUSE:
            raise ViewerError(f"--port {port}: already in use on {host} (another 'warpmag view' or another program); pass another --port, or --port 0 for a free one") from None
        if exc.errno == errno.EACCES:
            raise ViewerError(f"--port {port}: not allowed on {host} (ports below 1024 need privileges); pass --port 8765 or --port 0") from None
        raise ViewerError(f"--host {host} --port {port}: cannot listen there ({exc.strerror or exc})") from None
    print(f"warpmag view: {traj.path} ({info['frames']} frames of {info['particles']:,d} filings) at {srv.url}  (Ctrl-C stops)", flush=True)
    if host not in ("127.0.0.1", "localhost", "::1"):
        print(f"warpmag view: listening on {host}: reachable from other machines on the network", file=sys.stderr, flush=True)
    if open_browser:
        import webbrowser

        threading.Thread(target=webbrowser.open, args=(srv.url,), daemon=True).start()
    # SIGTERM stops it like Ctrl-C; and Ctrl-C stops it even where SIGINT came in ignored (a
    # background job of a non-interactive shell inherits SIG_IGN, so Python would raise no
    # KeyboardInterrupt)
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _interrupt) if main else None
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler) if main else None
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        srv.server_close()
        if srv.preparing is not None:  # not left mid-read at exit (it may hold h5py's lock, which exit needs)
            srv.preparing.join(timeout=60)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
            signal.signal(signal.SIGINT, previous_int)
    print("warpmag view: stopped", flush=True)
    return 0
