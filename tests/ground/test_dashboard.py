"""The dashboard's model and HTTP server, and the live Foxglove server, over real sockets on
loopback: page and state served, operator commands reach the sink, malformed requests get
4xx answers, and both servers survive a client that disconnects mid-request."""

from __future__ import annotations

import http.client
import json
import socket
import time

import pytest

from ground.dashboard import DashboardServer, DashboardState, report_from_record
from ground.station import view_of
from protocol.messages import AgentReport
from protocol.mission import load_mission

websocket = pytest.importorskip("websocket", reason="websocket-client is not installed")


def _report(i: int, alt: float, phase: str = "takeoff") -> AgentReport:
    # headings all 0: vehicle 1 is 6 m ahead (north) of 0, vehicle 2 3 m ahead and 5.2 m to
    # the left: the desired triangle (ENU) seen in each level frame (forward, right; cm)
    nb = tuple((j, 400, 900, x, y, yaw) for j, x, y, yaw in (
        ((1, 600, 0, 0), (2, 300, -520, 0)) if i == 0 else
        ((0, -600, 0, 0), (2, -300, -520, 0)) if i == 1 else
        ((0, -300, 520, 0), (1, 300, 520, 0))))
    return AgentReport(i, 1, 0, phase, (), alt, 1, 0.03, 0.0, False, "none", 0.5, nb,
                       tx_bps=2400.0 + i, rx_bps=4800.0)


def _state() -> DashboardState:
    m = load_mission("triangle3")
    st = DashboardState(m)
    for i in range(3):
        rep = _report(i, 5.0 + i)
        st.on_report(rep.to_record(), view_of(rep, 1.0), 1.0)
    st.on_status("takeoff", float("nan"), frozenset({0, 1, 2}), 1.0)
    return st


def test_state_snapshot_vehicles_layout_links_and_acks() -> None:
    st = _state()
    snap = st.snapshot()
    assert [v["id"] for v in snap["vehicles"]] == [0, 1, 2]
    assert [v["altitude_m"] for v in snap["vehicles"]] == [5.0, 6.0, 7.0]
    assert all(v["alive"] and v["estimates"] == 2 for v in snap["vehicles"])
    assert snap["vehicles"][0]["estimate_age_s"] == pytest.approx(0.4)
    # the reported relative positions form the desired triangle: desired == solved layout
    top = snap["top"]
    assert top["ids"] == [0, 1, 2]
    for p, q in zip(top["positions"], top["desired"], strict=True):
        assert p == pytest.approx(q, abs=0.05)
    assert snap["links"]["uav2->uav0"] == 2402.0 and len(snap["links"]) == 6
    st.on_command(5, "hold", 2.0)
    st.on_command(5, "hold", 3.0)  # a resend
    for i in range(3):
        st.on_ack(i, 5, True, "", 3.5)
    st.on_status("hold", 0.01, frozenset({0, 1, 2}), 4.0)
    snap = st.snapshot()
    assert snap["phase"] == "hold" and snap["team_error"] == 0.01
    cmd = snap["commands"][-1]
    assert cmd["name"] == "hold" and cmd["sent"] == 2 and cmd["acks"] == {
        "0": "ok", "1": "ok", "2": "ok"}
    json.dumps(snap, allow_nan=False)  # strict JSON for the page


def test_report_record_round_trip() -> None:
    rep = _report(1, 12.5, "formation")
    assert report_from_record(rep.to_record()) == rep


def _get(port: int, path: str) -> tuple[int, bytes, str]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.request("GET", path)
    r = conn.getresponse()
    body = r.read()
    conn.close()
    return r.status, body, r.getheader("Content-Type") or ""


def _post(port: int, body: bytes, headers: dict[str, str] | None = None) -> tuple[int, dict]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.request("POST", "/api/command", body=body, headers=headers or {})
    r = conn.getresponse()
    doc = json.loads(r.read())
    conn.close()
    return r.status, doc


def test_server_page_state_commands_and_bad_requests() -> None:
    st = _state()
    sent: list[str] = []

    def sink(cmd: str) -> str:
        sent.append(cmd)
        return "queued"

    with DashboardServer(st, port=0, command_sink=sink) as srv:
        assert srv.url == f"http://127.0.0.1:{srv.port}/"
        status, body, ctype = _get(srv.port, "/")
        assert status == 200 and ctype.startswith("text/html")
        assert b"/static/app.js" in body and b'data-command="hold"' in body
        status, body, ctype = _get(srv.port, "/static/app.js")
        assert status == 200 and b"dataset.vehicle" in body
        assert _get(srv.port, "/static/style.css")[0] == 200
        status, body, _ = _get(srv.port, "/api/state")
        assert status == 200 and json.loads(body)["vehicles"][2]["altitude_m"] == 7.0
        assert _post(srv.port, b'{"command": "hold"}') == (202, {"command": "hold",
                                                                 "answer": "queued"})
        assert sent == ["hold"]
        # malformed and refused requests
        assert _post(srv.port, b"{not json")[0] == 400
        assert _post(srv.port, b'["hold"]')[0] == 400
        assert _post(srv.port, b'{"command": "selfdestruct"}')[0] == 400
        assert _post(srv.port, b"\xff\xfe")[0] == 400
        assert _get(srv.port, "/static/../dashboard.py")[0] == 404
        assert _get(srv.port, "/nothing")[0] == 404
        raw = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
        raw.sendall(b"POST /api/command HTTP/1.1\r\nContent-Length: 99999999\r\n\r\n")
        assert b" 400 " in raw.recv(200)
        raw.close()
        # a browser that goes away mid-request or mid-answer
        for req in (b"GET /api/st", b"POST /api/command HTTP/1.1\r\nContent-Length: 50\r\n\r\n{",
                    b"GARBAGE\r\n\r\n"):
            s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
            s.sendall(req)
            s.close()
        s = socket.create_connection(("127.0.0.1", srv.port), timeout=5)
        s.sendall(b"GET /api/state HTTP/1.1\r\nHost: x\r\n\r\n")
        s.close()  # before reading the answer
        assert sent == ["hold"]
        status, body, _ = _get(srv.port, "/api/state")  # still serving
        assert status == 200
        assert srv.rejects.snapshot()  # the bad requests were counted


def test_read_only_dashboard_refuses_commands() -> None:
    with DashboardServer(_state(), port=0) as srv:
        status, doc = _post(srv.port, b'{"command": "land"}')
        assert status == 409 and "read-only" in doc["error"]


def _connect(port: int):
    ws = websocket.create_connection(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"],
                                     timeout=10)
    info = json.loads(ws.recv())
    assert info["op"] == "serverInfo"
    adv = json.loads(ws.recv())
    assert adv["op"] == "advertise"
    return ws, {c["topic"]: c for c in adv["channels"]}


def test_live_foxglove_serves_channels_and_survives_bad_clients(free_port) -> None:
    from ground.live import LiveFoxglove

    m = load_mission("triangle3")
    live = LiveFoxglove(m, port=free_port())
    try:
        for i in range(3):
            rep = _report(i, 10.0)
            live.on_report(rep.to_record(), view_of(rep, 1.0), 1.0)
        live.on_status("formation", 0.02, frozenset({0, 1, 2}), 1.0)
        live.on_command(3, "hold", 1.1)
        live.on_ack(0, 3, True, "", 1.2)
        ws, chans = _connect(live.port)
        assert chans["/uav0/estimates"]["schemaName"] == "foxglove.SceneUpdate"
        assert chans["/ground/layout"]["schemaName"] == "foxglove.SceneUpdate"
        assert chans["/log"]["schemaName"] == "foxglove.Log"
        assert {"/ground/phase", "/ground/commands", "/ground/acks", "/links/wire",
                "/uav2/status"} <= set(chans)
        # malformed requests are answered with a status, the connection stays usable
        ws.send("not json")
        ws.send_binary(b"\x07garbage")
        ws.close()  # and the client goes away
        ws, chans = _connect(live.port)
        ws.send(json.dumps({"op": "subscribe",
                            "subscriptions": [{"id": 7, "channelId": chans["/log"]["id"]}]}))
        ws.settimeout(0.5)
        deadline = time.monotonic() + 10
        got = b""
        while time.monotonic() < deadline and b"vehicle 1 lost" not in got:
            live.on_event("vehicle 1 lost", 2.0)  # until the subscription is in place
            try:
                msg = ws.recv()
            except websocket.WebSocketTimeoutException:
                continue
            got = msg if isinstance(msg, bytes) else b""
        assert b"vehicle 1 lost" in got and got[0] == 1  # binary message data opcode
        ws.close()
    finally:
        live.close()
