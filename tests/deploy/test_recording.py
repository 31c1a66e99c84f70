"""run.mcap round trip (channels, Foxglove schemas, message counts against the records'
durations and rates) and replay equality, on a synthetic run folder written by the real
record writers (``conftest.make_run_folder``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

from deploy.recording import VIEW_SCHEMAS, write_run_mcap
from deploy.replay import replay
from deploy.report import write_report


def _summary(path: Path) -> tuple[dict[str, str | None], dict[str, str], dict[str, int]]:
    """(topic -> schema name, topic -> message encoding, topic -> message count)."""
    with open(path, "rb") as fh:
        summ = make_reader(fh).get_summary()
    assert summ is not None and summ.statistics is not None
    schemas = {c.topic: (summ.schemas[c.schema_id].name if c.schema_id else None)
               for c in summ.channels.values()}
    enc = {c.topic: c.message_encoding for c in summ.channels.values()}
    counts = {summ.channels[cid].topic: n
              for cid, n in summ.statistics.channel_message_counts.items()}
    return schemas, enc, counts


def test_mcap_channels_schemas_and_counts(synthetic_run) -> None:
    run = synthetic_run
    write_report(run.path, run.mission)
    st = write_run_mcap(run.path, run.mission)
    schemas, enc, counts = _summary(run.path / "run.mcap")
    # every 3-D channel carries its Foxglove well-known schema (protobuf)
    for pattern, name in VIEW_SCHEMAS.items():
        for i in range(3):
            topic = pattern.format(i=i)
            assert schemas[topic] == name, topic
            assert enc[topic] == "protobuf"
    for topic in ("/ground/phase", "/ground/commands", "/ground/team_error", "/links/wire",
                  "/uav0/status", "/records/truth.jsonl", "/records/ground.jsonl"):
        assert enc[topic] == "json", topic
    # counts follow the records' durations and rates
    states = int(round(run.duration_s * run.truth_rate_hz)) + 1
    assert run.states == states
    for topic in ("/eval/truth/poses", "/eval/truth/tf", "/eval/truth/scene"):
        assert counts[topic] == states
    assert counts["/records/truth.jsonl"] == states + 2  # + meta + one event line
    for i in range(3):
        assert counts[f"/uav{i}/estimates"] == run.est[i] > 0
        assert counts[f"/uav{i}/status"] == run.status[i] == int(run.duration_s * 2) - 1
        # one snapshot every 2 s of the 2 Hz camera
        assert counts[f"/uav{i}/camera/image"] == run.snapshots[i] == run.duration_s / 2
        assert counts[f"/uav{i}/camera/features"] == run.snapshots[i]
    assert counts["/log"] == run.events
    assert counts["/ground/commands"] == run.commands
    assert counts["/ground/phase"] == 4
    assert st.messages == counts
    # the 2-D/3-D messages decode and sit on the simulated clock
    with open(run.path / "run.mcap", "rb") as fh:
        times = [m.log_time for _s, c, m in make_reader(fh).iter_messages(
            topics=["/eval/truth/poses"])]
    span_s = (max(times) - min(times)) * 1e-9
    assert span_s == pytest.approx(run.duration_s, abs=1e-6)
    with open(run.path / "run.mcap", "rb") as fh:
        att = {a.name for a in make_reader(fh).iter_attachments()}
    assert {"mission.yaml", "bandwidth.json", "report.json", "sim_summary.json"} <= att


def test_phase_and_commands_carry_the_ground_records(synthetic_run) -> None:
    run = synthetic_run
    write_run_mcap(run.path, run.mission)
    with open(run.path / "run.mcap", "rb") as fh:
        msgs = {}
        for _s, c, m in make_reader(fh).iter_messages(topics=["/ground/phase",
                                                               "/ground/commands"]):
            msgs.setdefault(c.topic, []).append(json.loads(m.data))
    assert [p["phase"] for p in msgs["/ground/phase"]] == ["takeoff", "formation", "hold",
                                                          "landing"]
    assert [c["name"] for c in msgs["/ground/commands"]] == ["takeoff", "start", "land"]


def test_replay_reproduces_the_report_exactly(synthetic_run, tmp_path: Path) -> None:
    run = synthetic_run
    report = write_report(run.path, run.mission)
    report["cpu_s"] = {"sim": {"self": 1.0, "children": 0.0}}  # the launcher's accounting
    (run.path / "report.json").write_text(json.dumps(report, indent=2))
    write_run_mcap(run.path, run.mission)
    new, diff = replay(run.path)
    assert diff == []
    assert new == json.loads((run.path / "report.json").read_text())
    assert report["estimates"] > 0 and report["converged"] is not None
    assert (run.path / "replay" / "trajectories.png").stat().st_size > 10_000
    # the source records came back byte for byte (a cut last line included)
    for name in ("truth.jsonl", "ground.jsonl", "agent2.jsonl"):
        assert (run.path / "replay" / name).read_bytes().rstrip(b"\n") == \
            (run.path / name).read_bytes().rstrip(b"\n")
    # from a lone .mcap file, through the console command
    lone = tmp_path / "copy.mcap"
    lone.write_bytes((run.path / "run.mcap").read_bytes())
    out = subprocess.run([sys.executable, "-m", "deploy.cli", "replay", str(lone)],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "identical to the recorded report.json" in out.stdout
    assert json.loads((tmp_path / "copy" / "report.json").read_text()) == new


def test_replay_rejects_a_folder_without_recording(tmp_path: Path) -> None:
    out = subprocess.run([sys.executable, "-m", "deploy.cli", "replay", str(tmp_path)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "no recording" in out.stderr


def test_shipped_foxglove_layout_is_current_and_names_recorded_topics(synthetic_run) -> None:
    from deploy.foxglove_layout import LAYOUT_FILE, build_layout

    shipped = json.loads(LAYOUT_FILE.read_text())
    assert shipped == json.loads(build_layout(3))
    run = synthetic_run
    write_run_mcap(run.path, run.mission)
    schemas, _enc, _counts = _summary(run.path / "run.mcap")
    text = LAYOUT_FILE.read_text()
    for topic in ("/eval/truth/scene", "/eval/truth/poses", "/uav0/estimates",
                  "/uav1/camera/image", "/uav1/camera/features", "/log", "/ground/phase",
                  "/ground/team_error", "/links/wire", "/uav2/status"):
        assert f'"{topic}' in text, topic
        assert topic in schemas, topic


def test_replay_serves_the_dashboard_read_only(synthetic_run) -> None:
    import urllib.request

    from deploy.replay import restore_run_folder, serve_dashboard

    run = synthetic_run
    write_run_mcap(run.path, run.mission)
    restore_run_folder(run.path / "run.mcap", run.path / "replay")
    served = []

    def ready(url: str) -> None:
        with urllib.request.urlopen(url + "api/state", timeout=5) as r:
            served.append(json.loads(r.read())["replay"])

    state = serve_dashboard(run.path / "replay", port=0, speed=200.0, linger=False,
                            on_ready=ready)
    assert served == [True]
    snap = state.snapshot()
    assert snap["phase"] == "landing"
    assert [c["name"] for c in snap["commands"]] == ["takeoff", "start", "land"]
    assert [v["altitude_m"] for v in snap["vehicles"]] == [20.0, 20.0, 20.0]
    assert snap["error_history"] and snap["top"]["positions"] is not None


def test_replay_serves_foxglove_at_speed(synthetic_run, free_port) -> None:
    import threading

    websocket = pytest.importorskip("websocket", reason="websocket-client is not installed")
    from deploy.replay import serve_foxglove

    run = synthetic_run
    write_run_mcap(run.path, run.mission)
    port = free_port()
    ready = threading.Event()
    result: list[int] = []
    th = threading.Thread(target=lambda: result.append(serve_foxglove(
        run.path / "run.mcap", port, speed=3.0, on_ready=lambda _p: ready.set())), daemon=True)
    th.start()
    assert ready.wait(30)
    ws = websocket.create_connection(f"ws://127.0.0.1:{port}",
                                     subprotocols=["foxglove.sdk.v1"], timeout=10)
    chans: dict[str, dict] = {}
    got = b""
    while not got:
        msg = ws.recv()
        if isinstance(msg, bytes):
            got = msg
            continue
        doc = json.loads(msg)
        if doc.get("op") == "advertise":
            chans.update({c["topic"]: c for c in doc["channels"]})
            if "/eval/truth/poses" in chans:
                ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                    {"id": 1, "channelId": chans["/eval/truth/poses"]["id"]}]}))
    assert chans["/eval/truth/poses"]["schemaName"] == "foxglove.PosesInFrame"
    assert not any(t.startswith("/records/") for t in chans)
    assert got[0] == 1  # message data
    ws.close()
    th.join(60)
    assert result and result[0] > 1000


def test_matched_features_find_the_shared_view() -> None:
    import cv2
    import numpy as np

    from deploy.recording import matched_features

    rng = np.random.default_rng(0)
    g = cv2.GaussianBlur(rng.random((300, 400)), (0, 0), 3)
    ground = ((g - g.min()) / (g.max() - g.min()) * 255).astype(np.uint8)
    a, b = ground[:240, :320], ground[30:270, 60:380]  # two views, 60 x 30 px apart
    shared = matched_features(a, b)
    unrelated = matched_features(a, (rng.random((240, 320)) * 255).astype(np.uint8))
    assert len(shared) > 50 and len(shared) > 3 * len(unrelated)
    assert shared.shape[1] == 2 and np.all(shared[:, 0] >= 50)  # the overlap: x >= 60 in a
