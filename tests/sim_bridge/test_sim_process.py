"""`swarmsight sim` as a process: frames and clock over real Zenoh (loopback, multicast off),
control-key faults, MAVLink silence of a killed vehicle, clean SIGTERM shutdown with the
truth record flushed."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from agent.sim_camera import SimClock, ZenohCamera
from protocol.keys import FleetKeys
from protocol.mission import EXIT_BAD_MISSION, CameraConfig
from protocol.zenoh_config import ZenohSettings, open_session
from sim_bridge.simulator import find_free_port_base
from sim_bridge.truth import read_truth

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture()
def sim_process(tmp_path, free_port):
    base = find_free_port_base(3)
    zport = free_port()
    out = tmp_path / "run"
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", base))  # vehicle 0's MAVSDK-side port: we listen like MAVSDK
    gcs.setblocking(False)
    proc = subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "sim", "--mission", "triangle3", "--out", str(out),
         "--port-base", str(base), "--listen", f"tcp/127.0.0.1:{zport}"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True)
    try:
        yield proc, zport, out, gcs
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        gcs.close()


def _drain(sock: socket.socket) -> int:
    n = 0
    while True:
        try:
            sock.recvfrom(65535)
            n += 1
        except BlockingIOError:
            return n


def test_sim_process_frames_faults_and_shutdown(sim_process) -> None:
    proc, zport, out, gcs = sim_process
    keys = FleetKeys.for_fleet("demo")
    settings = ZenohSettings(connect=(f"tcp/127.0.0.1:{zport}",))
    with open_session(settings) as session:
        cams = {i: ZenohCamera(session, keys, i) for i in range(3)}
        clock = SimClock(session, keys)
        try:
            f1 = cams[1].wait(90.0)  # first start on a loaded machine builds the world
            assert f1 is not None, "no frame from the simulator"
            f2 = cams[1].wait(10.0)
            assert f1.image.shape == (240, 320) and f1.image.dtype == np.uint8
            assert np.allclose(f1.K, CameraConfig().intrinsics())
            assert f1.mount_pitch_deg == 90.0 and f1.vehicle_id == 1
            assert f2.sequence > f1.sequence
            assert f2.stamp_us - f1.stamp_us == 500_000 * (f2.sequence - f1.sequence)  # 2 Hz
            assert abs(f1.roll_rad) < 0.05 and abs(f1.pitch_rad) < 0.05  # IMU on the ground
            assert f1.image.std() > 2  # on the ground: a close, blurry view, but not blank
            now = clock.now_us()
            assert now is not None and now >= f2.stamp_us - 1_000_000

            assert _drain(gcs) > 0  # vehicle 0 is talking MAVLink
            session.put(keys.sim_control, b"\xff not json")
            session.put(keys.sim_control, json.dumps({"kind": "explode", "vehicle": 0}))
            session.put(keys.sim_control, json.dumps({"kind": "freeze_camera", "vehicle": 1}))
            session.put(keys.sim_control, json.dumps({"kind": "drop_camera", "vehicle": 2}))
            session.put(keys.sim_control, json.dumps({"kind": "kill", "vehicle": 0}))
            time.sleep(1.5)
            for c in cams.values():
                c.latest()  # forget frames captured before the faults
            _drain(gcs)
            a = cams[1].wait(5.0)
            b = cams[1].wait(5.0)
            assert a is not None and b is not None and b.stamp_us > a.stamp_us
            assert np.array_equal(a.image, b.image)  # frozen: same picture, new stamps
            assert cams[2].wait(2.0) is None  # dropped
            time.sleep(1.0)
            assert _drain(gcs) == 0  # killed vehicle is silent
            assert cams[0].wait(2.0) is None  # and its camera is dark
        finally:
            for c in cams.values():
                c.close()
            clock.close()

    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    stdout, _ = proc.communicate(timeout=30)
    assert proc.returncode == 0, stdout
    assert time.monotonic() - t0 < 15
    assert "achieved RTF" in stdout

    tr = read_truth(out / "truth.jsonl")
    assert tr.meta["n"] == 3 and tr.meta["mission"] == "triangle3"
    assert len(tr.t) > 20 and np.all(np.diff(tr.t) > 0)
    assert tr.pos_enu.shape[1:] == (3, 3)
    faults = [e["fault"] for e in tr.events_of("fault")]
    assert faults == ["freeze_camera", "drop_camera", "kill"]
    assert len(tr.events_of("control_rejected")) == 2
    assert tr.events[-1]["event"] == "shutdown"
    assert not tr.alive[-1, 0] and tr.alive[-1, 1:].all()
    summary = json.loads((out / "sim_summary.json").read_text())
    assert summary["achieved_rtf"] > 0.5
    assert summary["frames_per_camera"][1] >= 2


def test_sigint_shutdown_flushes_record(tmp_path) -> None:
    out = tmp_path / "run2"
    proc = subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "sim", "--mission", "grid9", "--out", str(out),
         "--port-base", str(find_free_port_base(9)), "--render", "off", "--no-zenoh"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        start_new_session=True)
    try:
        first = proc.stdout.readline()
        assert "9 vehicles" in first, first
        time.sleep(2.0)
        proc.send_signal(signal.SIGINT)
        rest, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 0, rest
    tr = read_truth(out / "truth.jsonl")
    assert tr.events[-1]["event"] == "shutdown" and len(tr.t) >= 20
    assert tr.pos_enu.shape[1] == 9
    assert json.loads((out / "sim_summary.json").read_text())["achieved_rtf"] > 0.3


def test_bad_mission_and_options_fail_cleanly(tmp_path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nformation: {shape: [[0, 0]], graph: complete}\nvehicles: []\n")
    r = subprocess.run([sys.executable, "-m", "deploy.cli", "sim", "--mission", str(bad)],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == EXIT_BAD_MISSION == 2 and "invalid mission" in r.stderr
    r = subprocess.run([sys.executable, "-m", "deploy.cli", "sim", "--mission", "triangle3",
                        "--speed", "0"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
