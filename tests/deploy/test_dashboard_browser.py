"""The dashboard in a real headless Chromium during a triangle3 run (launcher, simulator,
ground, three agents as processes): three ``data-vehicle`` elements whose altitude and phase
change as the vehicles climb, a click on ``hold`` that reaches all three agents (acks shown
on the page), a screenshot in the test's output folder, the dashboard still serving after
the browser is gone, and the interrupted run's ``run.mcap`` replaying to the same report.

Chromium is driven over the Chrome DevTools Protocol (``--remote-debugging-port``) with
``websocket-client``. Output folder: ``$SWARMSIGHT_E2E_OUT`` or the test's tmp folder."""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

import pytest

pytestmark = pytest.mark.slow
websocket = pytest.importorskip("websocket", reason="websocket-client is not installed")

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
ROWS_JS = """JSON.stringify({
  phase: document.querySelector('#phase').textContent,
  rows: [...document.querySelectorAll('[data-vehicle]')].map(e => ({
    id: e.dataset.vehicle, phase: e.querySelector('.phase').textContent,
    alt: e.dataset.altitude})),
  hold: [...document.querySelectorAll('#commands li[data-command="hold"]')].map(
    e => e.dataset.acks),
  commands: document.querySelector('#commands').textContent})"""


def _browser() -> str | None:
    return next((b for b in map(shutil.which, BROWSERS) if b), None)


def _read(path: Path) -> str:
    """The text of ``path`` so far ("" before it exists)."""
    return path.read_text(errors="replace") if path.exists() else ""


def _get_json(url: str, timeout: float = 2.0) -> Any:
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return json.loads(r.read())


def _wait_for(what: str, fn: Any, timeout_s: float, every_s: float = 0.5) -> Any:
    deadline = time.monotonic() + timeout_s
    last: Exception | None = None
    while time.monotonic() < deadline:
        try:
            v = fn()
            if v:
                return v
        except Exception as exc:  # not up yet
            last = exc
        time.sleep(every_s)
    raise AssertionError(f"timed out waiting for {what} ({last})")


class Cdp:
    """A minimal Chrome DevTools Protocol client (one page target)."""

    def __init__(self, ws_url: str) -> None:
        self.ws = websocket.create_connection(ws_url, timeout=30, suppress_origin=True)
        self._id = 0

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv())
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def eval(self, js: str) -> Any:
        res = self.call("Runtime.evaluate", expression=js, returnByValue=True)
        return res.get("result", {}).get("value")

    def close(self) -> None:
        self.ws.close()


def _stop(proc: subprocess.Popen[bytes], sig: int, timeout_s: float) -> None:
    if proc.poll() is not None:
        return
    try:
        os.killpg(proc.pid, sig)
        proc.wait(timeout=timeout_s)
    except (ProcessLookupError, subprocess.TimeoutExpired):
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait(timeout=10)


@pytest.mark.timeout(420)
def test_dashboard_in_headless_chromium(tmp_path: Path, free_port) -> None:
    browser = _browser()
    if browser is None:
        pytest.skip("no Chromium browser installed (.ci/run installs Debian's chromium)")
    out = Path(os.environ.get("SWARMSIGHT_E2E_OUT", tmp_path / "dashboard"))
    out.mkdir(parents=True, exist_ok=True)
    run = out / "run"
    speed = os.environ.get("SWARMSIGHT_E2E_SPEED", "1.0")
    dash_port, cdp_port = free_port(), free_port()
    launch_log = open(out / "launch.log", "wb")  # noqa: SIM115 (closed below)
    launcher = subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "launch", "triangle3", "--out", str(run),
         "--speed", speed, "--port-offset", "3000", "--dashboard-port", str(dash_port),
         "--no-profiler"],
        stdout=launch_log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
        start_new_session=True)
    chrome = subprocess.Popen(
        [browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
         "--no-first-run", "--no-default-browser-check", f"--user-data-dir={tmp_path / 'chr'}",
         f"--remote-debugging-port={cdp_port}", "--remote-allow-origins=*",
         "--window-size=1280,1000", "about:blank"],
        stdout=subprocess.DEVNULL, stderr=open(out / "chromium.log", "wb"),  # noqa: SIM115
        start_new_session=True)
    cdp = None
    url = f"http://127.0.0.1:{dash_port}/"
    try:
        targets = _wait_for("the browser's debugging port", lambda: [
            t for t in _get_json(f"http://127.0.0.1:{cdp_port}/json/list")
            if t.get("type") == "page"], 60)
        cdp = Cdp(targets[0]["webSocketDebuggerUrl"])
        _wait_for("the dashboard", lambda: _get_json(url + "api/state"), 120)
        cdp.call("Page.enable")
        cdp.call("Page.navigate", url=url)
        seen: dict[str, dict[str, Any]] = {}
        clicked = False
        page: dict[str, Any] = {}
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            page = json.loads(cdp.eval(ROWS_JS) or "{}") if cdp else {}
            for r in page.get("rows", []):
                s = seen.setdefault(r["id"], {"phases": [], "alts": []})
                if not s["phases"] or s["phases"][-1] != r["phase"]:
                    s["phases"].append(r["phase"])
                if r["alt"]:
                    s["alts"].append(float(r["alt"]))
            # the operator holds once the formation flies on vision: every agent has
            # accepted estimates of its neighbours (the recording's estimate channels)
            if page.get("phase") == "formation" and not clicked and all(
                    '"kind": "est"' in _read(run / f"agent{i}.jsonl") for i in range(3)):
                cdp.eval("document.querySelector('button[data-command=\"hold\"]').click()")
                clicked = True
            if clicked and "0,1,2" in page.get("hold", []):
                break
            if launcher.poll() is not None:
                break
            time.sleep(0.5)
        shot = cdp.call("Page.captureScreenshot", format="png")
        (out / "dashboard.png").write_bytes(base64.b64decode(shot["data"]))
        (out / "page.json").write_text(json.dumps({"last": page, "seen": seen}, indent=1))
        # three vehicle elements whose altitude and phase changed as they climbed
        assert sorted(seen) == ["0", "1", "2"], seen
        for vid, s in seen.items():
            assert min(s["alts"]) < 2.0 and max(s["alts"]) > 10.0, (vid, s["alts"][::10])
            # e.g. boot, ready, takeoff, climb, hover (the hold may come before "formation")
            assert len(set(s["phases"]) - {"unknown"}) >= 3, (vid, s["phases"])
        assert clicked, f"the page never showed the formation phase: {page}"
        assert "0,1,2" in page["hold"], page  # the hold reached all three agents: acks
        assert "0: ok" in page["commands"] and "2: ok" in page["commands"]
        assert (out / "dashboard.png").stat().st_size > 10_000
        # the browser goes away; the dashboard keeps serving
        cdp.close()
        cdp = None
        _stop(chrome, signal.SIGKILL, 10)
        assert _get_json(url + "api/state")["phase"] in ("hold", "landing", "done")
    finally:
        if cdp is not None:
            cdp.close()
        _stop(chrome, signal.SIGKILL, 10)
        _stop(launcher, signal.SIGINT, 90)
        launch_log.close()
    # the interrupted run still leaves its recording, and it replays to the same report
    from mcap.reader import make_reader

    from deploy.replay import replay

    with open(run / "run.mcap", "rb") as fh:
        reader = make_reader(fh)
        summ = reader.get_summary()
        cmds = [json.loads(m.data)["name"] for _s, _c, m in reader.iter_messages(
            topics=["/ground/commands"])]
    assert "hold" in cmds
    assert summ is not None and summ.statistics is not None
    counts = {summ.channels[c].topic: n for c, n in summ.statistics.channel_message_counts.items()}
    names = {c.topic: summ.schemas[c.schema_id].name for c in summ.channels.values()}
    states = [json.loads(ln) for ln in (run / "truth.jsonl").read_text().splitlines()
              if '"type":"state"' in ln]
    dur = states[-1]["t"] - states[0]["t"]
    rate = 20.0  # triangle3: sim.truth_rate_hz
    assert counts["/eval/truth/poses"] == len(states)
    assert abs(counts["/eval/truth/poses"] - (dur * rate + 1)) <= 0.02 * dur * rate
    for i in range(3):
        assert names[f"/uav{i}/estimates"] == "foxglove.SceneUpdate"
        assert 1 <= counts.get(f"/uav{i}/camera/image", 0) <= dur / 2 + 1
        st = [json.loads(ln)["t"] for ln in (run / f"agent{i}.jsonl").read_text().splitlines()
              if '"kind": "status"' in ln]
        span = st[-1] - st[0]  # the agent's status records: 2 Hz of its (simulated) clock
        assert counts[f"/uav{i}/status"] == len(st)
        assert abs(len(st) - (2 * span + 1)) <= 0.25 * 2 * span  # loop ticks under load
    assert names["/eval/truth/tf"] == "foxglove.FrameTransforms"
    _report, diff = replay(run)
    assert diff == []
