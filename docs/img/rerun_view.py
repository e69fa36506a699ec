"""Regenerate docs/img/rerun_view.png: the Rerun view of a variable-friction run, rendered headless.

Run (from the repository root; needs Debian's ``chromium``)::

    PYTHONPATH=. MUJOCO_GL=egl python docs/img/rerun_view.py [--out docs/img/rerun_view.png]

What it does, all on 127.0.0.1: records ``sttw sim --scenario variable-friction --estimator ekf``
to a temporary ``.rrd`` (the Rerun sink with its blueprint), serves it with ``rerun FILE
--serve-web --bind 127.0.0.1``, opens the web viewer in headless Chromium (software WebGL:
SwiftShader; no background networking, component updates, sync or first-run; a fresh profile)
(the recording served to it over HTTP by this script) driven over the DevTools protocol on a loopback port,
waits for the viewer to load, takes a screenshot and stores it as a 256-colour PNG (small enough for the
README). Every process it starts runs in its own process group, ended by that group's id (the viewer binary
and Chromium's helpers with it).

The native viewer's ``--headless --screenshot-to`` does not work here: it panics with
"Failed to get render context" on llvmpipe (rerun 0.46.1).
"""

from __future__ import annotations

import argparse
import base64
import functools
import http.server
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
import urllib.request
from pathlib import Path

#: Viewport (CSS pixels) of the screenshot.
WIDTH, HEIGHT = 1600, 900
#: Seconds given to the web viewer to load the wasm and the recording and to lay the views out.
SETTLE_S = 25.0
#: Where the viewer draws the time line at this viewport: near its right end, and its height (pixels).
TIMELINE_END_X, TIMELINE_Y = 1388, 886
CHROMIUM_FLAGS = (
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--use-gl=angle",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-default-apps",
    "--disable-extensions",
    "--remote-debugging-address=127.0.0.1",
)


def _end_group(process: subprocess.Popen, sig: int) -> None:
    """Signal the process group ``process`` leads (it was started with ``start_new_session``)."""
    try:
        os.killpg(process.pid, sig)
    except ProcessLookupError:
        pass


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(url: str, timeout_s: float) -> bytes:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2) as response:
                return response.read()
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.3)


class _FileHandler(http.server.SimpleHTTPRequestHandler):
    """Serves the recording to the web viewer (another port: a CORS header), quietly."""

    def end_headers(self) -> None:
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, *args) -> None:
        return None


def record(path: Path) -> None:
    """A variable-friction run (tiles, EKF: the estimate's bike differs from the truth's) into ``path``."""
    from sttw_stack.app.cli import main

    code = main(
        [
            "sim",
            "--scenario",
            "variable-friction",
            "--duration",
            "8",
            "--estimator",
            "ekf",
            "--rerun",
            str(path),
            "--json",
        ]
    )
    if code != 0:
        raise SystemExit(f"the run failed (exit {code})")


def screenshot(rrd: Path, out: Path, work: Path) -> None:
    """Serve ``rrd`` to the web viewer, render it in headless Chromium, save a 256-colour PNG at ``out``."""
    from PIL import Image
    from websockets.sync.client import connect

    rerun = Path(sys.executable).with_name("rerun")
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise SystemExit("chromium not found (apt-get install -y chromium)")
    web_port, grpc_port, devtools_port = _free_port(), _free_port(), _free_port()
    env = dict(os.environ, RERUN_TELEMETRY_ENABLED="false")
    # The sink sends small chunks as the run goes (a few per series and 0.2 s); merged, the web
    # viewer ingests the file in a few frames instead of thousands (it is slow on SwiftShader).
    optimized = work / "view.optimized.rrd"
    subprocess.run(
        [str(rerun), "rrd", "optimize", str(rrd), "-o", str(optimized)],
        check=True,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        timeout=300,
    )
    rrd = optimized
    processes: list[subprocess.Popen] = []
    # The .rrd over HTTP: the web viewer loads a file URL whole (much faster than streaming it over gRPC).
    files = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), functools.partial(_FileHandler, directory=str(rrd.parent))
    )
    threading.Thread(target=files.serve_forever, daemon=True).start()
    try:
        # Its own process group: the `rerun` script runs the viewer binary as a child, which a
        # signal to the script alone would leave behind.
        processes.append(
            subprocess.Popen(
                [
                    str(rerun),
                    "--serve-web",
                    "--bind",
                    "127.0.0.1",
                    "--web-viewer-port",
                    str(web_port),
                    "--port",
                    str(grpc_port),
                ],
                stdout=subprocess.DEVNULL,
                stderr=open(work / "rerun.log", "w"),
                env=env,
                start_new_session=True,
            )
        )
        _wait_for(f"http://127.0.0.1:{web_port}/", 30)
        processes.append(
            subprocess.Popen(
                [
                    chromium,
                    *CHROMIUM_FLAGS,
                    f"--remote-debugging-port={devtools_port}",
                    f"--user-data-dir={work / 'profile'}",
                    f"--window-size={WIDTH},{HEIGHT}",
                    "about:blank",
                ],
                stdout=subprocess.DEVNULL,
                stderr=open(work / "chromium.log", "w"),
                start_new_session=True,
            )
        )
        _wait_for(f"http://127.0.0.1:{devtools_port}/json/version", 30)
        pages = json.loads(_wait_for(f"http://127.0.0.1:{devtools_port}/json/list", 10))
        page = next(p for p in pages if p.get("type") == "page")
        recording = f"http://127.0.0.1:{files.server_address[1]}/{urllib.parse.quote(rrd.name)}"
        viewer = f"http://127.0.0.1:{web_port}/?url=" + urllib.parse.quote(recording, safe="")
        with connect(page["webSocketDebuggerUrl"], max_size=64 * 2**20) as ws:
            counter = iter(range(1, 1 << 30))

            def call(method: str, **params) -> dict:
                ident = next(counter)
                ws.send(json.dumps({"id": ident, "method": method, "params": params}))
                while True:
                    reply = json.loads(ws.recv(timeout=60))
                    if reply.get("id") == ident:
                        if "error" in reply:
                            raise RuntimeError(f"{method}: {reply['error']}")
                        return reply.get("result", {})

            call(
                "Emulation.setDeviceMetricsOverride",
                width=WIDTH,
                height=HEIGHT,
                deviceScaleFactor=1,
                mobile=False,
            )
            call("Page.navigate", url=viewer)
            time.sleep(SETTLE_S)
            # Pause the playback (space), then click the time line near its right end (the end of the run).
            for kind in ("rawKeyDown", "keyUp"):
                call("Input.dispatchKeyEvent", type=kind, key=" ", code="Space", windowsVirtualKeyCode=32)
            time.sleep(1.0)
            for kind in ("mousePressed", "mouseReleased"):
                call(
                    "Input.dispatchMouseEvent",
                    type=kind,
                    x=TIMELINE_END_X,
                    y=TIMELINE_Y,
                    button="left",
                    clickCount=1,
                )
            time.sleep(8.0)  # a few (slow, software-rendered) frames at the new time
            data = base64.b64decode(call("Page.captureScreenshot", format="png")["data"])
    finally:
        files.shutdown()
        for process in reversed(processes):  # each started in its own group: end the group by its id
            _end_group(process, signal.SIGTERM)
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:
                _end_group(process, signal.SIGKILL)
                process.wait(10)
    image = Image.open(io.BytesIO(data)).convert("RGB").quantize(colors=256, method=Image.Quantize.MEDIANCUT)
    buffer = io.BytesIO()
    image.save(buffer, format="PNG", optimize=True)
    out.write_bytes(buffer.getvalue())
    print(f"wrote {out} ({len(buffer.getvalue()) / 1024:.0f} KB)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default=str(Path(__file__).with_suffix(".png")))
    parser.add_argument(
        "--rrd", default=None, help="the recording to screenshot (recorded there first if missing)"
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="sttw-rerun-view-") as tmp:
        work = Path(tmp)
        rrd = Path(args.rrd) if args.rrd else work / "view.rrd"
        if not rrd.exists():
            record(rrd)
        screenshot(rrd, Path(args.out), work)


if __name__ == "__main__":
    main()
