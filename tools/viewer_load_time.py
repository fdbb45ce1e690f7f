"""Time the browser viewer's first frame: from navigation to the frame drawn (GPU finished).

    python tools/viewer_load_time.py RUN_DIR|TRAJECTORY.h5 [--trials 5] [--size 1280x800] [--query 'quads=rect']

Starts the viewer's server on a free port, opens the page in headless Chromium (SwiftShader:
WebGL2 on the CPU) with a fresh page each trial, and prints the time from navigation start to
the first frame on screen (the page's ``firstFrameMs``: scene, shaders and the last frame
fetched, uploaded, drawn, and a pixel read back), then the time of a redraw after a camera
move, and the page's marks (``window.warpmagViewer.timing``: ms since navigation). The server
prepares the scene and the last frame while the browser starts, as ``warpmag view`` does; the
first trial is a browser that has compiled no shader yet.
"""

import argparse
import statistics
import threading
import time

from selenium import webdriver
from selenium.webdriver.chrome.service import Service

from warpmag.viewer import start_in_thread

ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
ap.add_argument("trajectory")
ap.add_argument("--trials", type=int, default=5)
ap.add_argument("--size", default="1280x800", help="browser window WxH")
ap.add_argument("--query", default="", help="URL parameters of the page, e.g. 'quads=rect'")
args = ap.parse_args()

srv, _ = start_in_thread(args.trajectory)
threading.Thread(target=srv.state.prepare, daemon=True).start()  # as `warpmag view` does while the browser starts
opts = webdriver.ChromeOptions()
for a in ("--headless=new", "--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader", f"--window-size={args.size.replace('x', ',')}"):
    opts.add_argument(a)
drv = webdriver.Chrome(options=opts, service=Service("/usr/bin/chromedriver"))
drv.set_script_timeout(120)
first, redraw = [], []
try:
    for trial in range(args.trials):
        drv.get("about:blank")
        drv.get(srv.url + (f"?{args.query}" if args.query else ""))
        t0 = time.time()
        while time.time() - t0 < 120:
            st = drv.execute_script("const V = window.warpmagViewer; return V && (V.firstFrameMs || V.errors.length) ? [V.firstFrameMs, V.particles, V.errors] : null")
            if st:
                break
            time.sleep(0.02)
        if not st or st[2]:
            raise SystemExit(f"the page failed: {st}")
        ms = drv.execute_script(
            "const V = window.warpmagViewer, gl = document.getElementById('view').getContext('webgl2'), px = new Uint8Array(4);"
            "V.camera.position[0] += 1e-4; const t0 = performance.now(); window.warpmagViewer.snapshot();"
            "gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, px); return performance.now() - t0;"
        )
        size = drv.execute_script("const c = document.getElementById('view'); return [c.width, c.height]")
        first.append(st[0])
        redraw.append(ms)
        timing = drv.execute_script("return window.warpmagViewer.timing")
        print(f"trial {trial}: {st[1]:,d} filings, {size[0]}x{size[1]} px: first frame {st[0]:.0f} ms, redraw {ms:.0f} ms; {timing}", flush=True)
finally:
    drv.quit()
    srv.shutdown()
print(f"first frame: median {statistics.median(first):.0f} ms, min {min(first):.0f} ms; redraw median {statistics.median(redraw):.0f} ms")
