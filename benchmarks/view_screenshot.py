"""The README's screenshot of `castigliano view` (docs/img/view.png), made without a screen.

    python benchmarks/view_screenshot.py EST.parquet --start 24.0 -o docs/img/view.png

Serves the view (:func:`castigliano.view.show`, ``serve=True``) on this machine, opens it in
headless Chromium (Debian's ``chromium`` package: WebGL in software, SwiftShader) through the
DevTools protocol, waits for the scene, closes viser's "software rendering" notice and saves the
page as PNG. Nothing is drawn by hand: this is the live viewer a user gets in a browser.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import shutil
import socket
import subprocess
import time
import urllib.request
from pathlib import Path


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def screenshot(url: str, out: Path, *, wait: float, width: int, height: int) -> None:
    import websockets  # a dependency of viser

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        raise SystemExit("needs Chromium: apt-get install -y chromium")
    port = _free_port()
    proc = subprocess.Popen(
        [chromium, "--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         f"--window-size={width},{height}", f"--remote-debugging-port={port}", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        for _ in range(200):
            try:
                tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=2))
                break
            except OSError:
                time.sleep(0.2)
        ws_url = next(t["webSocketDebuggerUrl"] for t in tabs if t["type"] == "page")
        async with websockets.connect(ws_url, max_size=2**28) as ws:
            ids = iter(range(1, 1 << 30))

            async def call(method: str, **params: object) -> dict:
                i = next(ids)
                await ws.send(json.dumps({"id": i, "method": method, "params": params}))
                while True:
                    msg = json.loads(await ws.recv())
                    if msg.get("id") == i:
                        return msg

            await call("Page.enable")
            await call(
                "Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False
            )
            await call("Page.navigate", url=url)
            await asyncio.sleep(wait)
            close = "document.querySelectorAll('.mantine-Notification-closeButton').forEach(b => b.click())"
            await call("Runtime.evaluate", expression=close)
            await asyncio.sleep(3.0)
            shot = await call("Page.captureScreenshot", format="png")
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(base64.b64decode(shot["result"]["data"]))
    finally:
        proc.terminate()
        proc.wait()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("estimates", type=Path)
    ap.add_argument("--model", default="exo2d")
    ap.add_argument("--start", type=float, default=None, help="the time shown [s]")
    ap.add_argument("-o", "--output", type=Path, default=Path("docs/img/view.png"))
    ap.add_argument("--wait", type=float, default=40.0, help="seconds for the page to load and draw")
    ap.add_argument("--size", default="1280x800")
    args = ap.parse_args()
    import castigliano as cg
    from castigliano.view import build_scene, read_view_table, show

    model = cg.load_model(args.model)
    scene = build_scene(model, read_view_table(args.estimates, model))
    server = show(scene, serve=True, port=_free_port(), block=False, start=args.start)
    try:
        w, h = (int(v) for v in args.size.split("x"))
        asyncio.run(
            screenshot(f"http://127.0.0.1:{server.get_port()}/", args.output, wait=args.wait, width=w, height=h)
        )
    finally:
        server.stop()
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
