"""The live view keeping up with scenario 5: ``make bench-view``.

A real master (in this process, the control API under uvicorn on 127.0.0.1) runs scenario 5 in
real time; headless chromium (Debian's, tests/support/browser.py) signs in through the form and
watches it for ``--steps`` steps. Measured: the bytes of each step's frame (the master's side),
the page's drawing time per frame, and how far the page's step fell behind the master's. The
page is then photographed for the README (``docs/images/view-scenario5.png``) and the run is
stopped. Last line:

    view: robots=100 steps=… frame_bytes_p50=… frame_bytes_max=… draw_ms_mean=… draw_ms_max=…
          behind_steps_max=… observe_ms_max=…
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import docker
import httpx
import uvicorn

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests" / "support"))
from browser import chromium, sign_in, wait_js  # noqa: E402

from rune_master.control.api import control_app  # noqa: E402
from rune_master.control.inputs import InputFolders  # noqa: E402
from rune_master.control.server import image_tag  # noqa: E402
from rune_master.control.testbed import Testbed  # noqa: E402
from rune_master.site.containers import DockerRuntime  # noqa: E402

TOKEN = "bench-view-token"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="scenario5")
    ap.add_argument("--steps", type=int, default=240, help="steps watched (4 a second)")
    ap.add_argument("--screenshot", type=Path, default=ROOT / "docs/images/view-scenario5.png")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="rune-bench-view-") as tmp:
        testbed = Testbed(DockerRuntime(docker.from_env()), image_tag(), Path(tmp) / "results",
                          Path(tmp) / "compose", write_summary=False,
                          inputs=InputFolders.of([ROOT / "scenarios"]))
        server = uvicorn.Server(uvicorn.Config(control_app(testbed, TOKEN), host="127.0.0.1",
                                               port=0, log_level="warning"))
        thread = threading.Thread(target=server.run, daemon=True)
        thread.start()
        while not server.started:
            time.sleep(0.05)
        base = f"http://127.0.0.1:{server.servers[0].sockets[0].getsockname()[1]}"
        client = httpx.Client(base_url=base, headers={"Authorization": f"Bearer {TOKEN}"},
                              timeout=60)
        folder = ROOT / "scenarios" / args.scenario
        exp = client.post("/v1/experiments", json={
            "scenario": str(folder / "scenario.yaml"),
            "definition": str(folder / "experiment.rune"), "mode": "realtime"}).json()["id"]
        client.post(f"/v1/experiments/{exp}/start")
        run = testbed.get(exp)
        print(f"# {args.scenario}: bringing up {len(run.robots)} robots", flush=True)
        try:
            with chromium(Path(tmp) / "profile") as driver:
                sign_in(driver, f"{base}/v1/experiments/{exp}/view", TOKEN)
                wait_js(driver, "runeView.step >= 1", 900, "the first steps")
                frames, behind = [], []
                start = client.get(f"/v1/experiments/{exp}").json()["step"]
                seen = start
                while seen < start + args.steps and not run.over:
                    time.sleep(0.25)
                    master = run.engine.status.step if run.engine else 0
                    page = driver.execute_script("return runeView.step")
                    behind.append(master - page)
                    if master != seen:
                        frames.append(run.view.last_frame_bytes)
                        seen = master
                draw = driver.execute_script(
                    "return [runeView.drawMsMean, runeView.drawMsMax, runeView.draws]")
                args.screenshot.parent.mkdir(parents=True, exist_ok=True)
                driver.save_screenshot(str(args.screenshot))
        finally:
            client.post(f"/v1/experiments/{exp}/stop")
            server.should_exit = True
            thread.join(600)
    print(f"# screenshot: {args.screenshot}", flush=True)
    print(f"view: robots={len(run.robots)} steps={len(frames)} "
          f"frame_bytes_p50={statistics.median(frames):.0f} frame_bytes_max={max(frames)} "
          f"draw_ms_mean={draw[0]:.2f} draw_ms_max={draw[1]:.2f} draws={draw[2]} "
          f"behind_steps_max={max(behind)} observe_ms_max={run.view.observe_ms_max:.2f}",
          flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
