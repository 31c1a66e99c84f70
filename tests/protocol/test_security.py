"""Pure parts of ``protocol.security``: the mission's ``security:`` section, key
expression matching, rules per role pair, endpoints, refusal counting."""

from __future__ import annotations

from pathlib import Path

import pytest

from protocol.mission import MissionError, load_mission, parse_mission
from protocol.security import (
    SecurityError,
    _intersects,
    access_control,
    apply_security,
    count_refusals,
    fleet_roles,
    keys_dir_of,
    secure_endpoint,
)
from protocol.zenoh_config import ZenohSettings


def _with_security(sec: object) -> dict:
    d = load_mission("triangle3").to_dict()
    d["security"] = sec
    return d


def test_security_section_defaults_and_validation(tmp_path: Path) -> None:
    m = load_mission("triangle3")
    assert m.security.keys is None and not m.security.insecure
    assert m.security.command_window_s == 5.0
    assert parse_mission(m.to_dict()).security == m.security  # round trip
    m2 = parse_mission(_with_security({"keys": "fleetkeys", "command_window_s": 2.5}),
                       source=str(tmp_path / "m.yaml"))
    assert keys_dir_of(m2) == tmp_path / "fleetkeys"  # relative to the mission file
    assert keys_dir_of(m2, "/elsewhere") == Path("/elsewhere")
    with pytest.raises(MissionError, match="security.command_window_s"):
        parse_mission(_with_security({"command_window_s": 0}))
    with pytest.raises(MissionError, match="security.insecure"):
        parse_mission(_with_security({"insecure": "yes"}))
    with pytest.raises(MissionError, match="security.key: unknown field"):
        parse_mission(_with_security({"key": "x"}))


def test_apply_security_insecure_says_so() -> None:
    lines: list[str] = []
    m = parse_mission(_with_security({"insecure": True}))
    s, mode = apply_security(ZenohSettings(), m, "ground", log=lines.append)
    assert mode == "insecure" and not s.secure and "INSECURE" in lines[0]
    with pytest.raises(SecurityError, match="not found"):
        apply_security(ZenohSettings(), m, "ground", keys="/nonexistent/keys")


def test_key_expression_matching() -> None:
    p = "swarmsight/demo/@v1"
    assert _intersects(f"{p}/uav/*/status", f"{p}/uav/3/status")
    assert _intersects(f"{p}/uav/**", f"{p}/uav/3/features")
    assert not _intersects(f"{p}/uav/**", f"{p}/sim/uav/0/camera/0")
    assert not _intersects("swarmsight/**", f"{p}/uav/0/status")  # verbatim @v1 chunk
    assert _intersects("swarmsight/*/@v1/**", f"{p}/uav/0/status")


def test_rules_pair_roles_exactly() -> None:
    specs = fleet_roles(load_mission("triangle3"))
    acl = access_control("vehicle-0", specs)
    assert acl["default_permission"] == "deny" and acl["enabled"]
    assert {s["id"] for s in acl["subjects"]} == {"ground", "sim", "profiler", "vehicle-1",
                                                  "vehicle-2"}
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["vehicle-1:ingress:put"]["key_exprs"] == [
        "swarmsight/demo/@v1/uav/1/features", "swarmsight/demo/@v1/uav/1/status",
        "swarmsight/demo/@v1/uav/1/coord"]
    assert "profiler:egress:put" in rules and "profiler:ingress:put" not in rules
    with pytest.raises(SecurityError, match="unknown role"):
        access_control("vehicle-9", specs)


def test_leader_mission_rules_steer_only_ground_to_leader() -> None:
    """Leader-follower: only the ground puts ``ground/steer`` and only the leader hears it;
    feed-forward (``uav/<id>/lead``) flows between neighbours only."""
    d = load_mission("triangle3").to_dict()
    d["formation"]["leader"] = 0
    d["formation"]["graph"] = [[0, 1], [1, 2]]
    specs = fleet_roles(parse_mission(d))
    p = "swarmsight/demo/@v1"
    assert f"{p}/ground/steer" in specs["ground"].puts
    assert f"{p}/ground/steer" in specs["vehicle-0"].subs
    assert all(f"{p}/ground/steer" not in specs[f"vehicle-{i}"].subs for i in (1, 2))
    assert all(f"{p}/ground/steer" not in specs[f"vehicle-{i}"].puts for i in (0, 1, 2))
    leader_acl = {r["id"]: r for r in access_control("vehicle-0", specs)["rules"]}
    assert f"{p}/ground/steer" in leader_acl["ground:ingress:put"]["key_exprs"]
    other = {r["id"]: r for r in access_control("vehicle-2", specs)["rules"]}
    assert f"{p}/ground/steer" not in other["ground:ingress:put"]["key_exprs"]
    assert f"{p}/uav/1/lead" in other["vehicle-1:ingress:put"]["key_exprs"]
    # 0 and 2 are not neighbours here: no feed-forward between them
    assert f"{p}/uav/0/lead" not in other["vehicle-0:ingress:put"]["key_exprs"]
    plain = fleet_roles(load_mission("triangle3"))
    assert f"{p}/ground/steer" not in plain["ground"].puts


def test_endpoints_and_refusal_lines() -> None:
    assert secure_endpoint("tcp/10.0.0.2:7450") == "tls/10.0.0.2:7450"
    with pytest.raises(SecurityError):
        secure_endpoint("udp/10.0.0.2:7450")
    log = ("x WARN acc-0 zenoh_link_tls::unicast: peer sent no certificates. Hint: y\n"
           "x TRACE rx-1 zenoh::net::routing::interceptor: Msg intercepted!\n"
           "x WARN acc-0 zenoh_link_tls::unicast: invalid peer certificate: certificate "
           "expired: verification time 1 (UNIX), but certificate is not valid after 0. Hint\n")
    r = count_refusals(log)
    assert r.messages == 1 and r.connections == 2
    assert r.connection_reasons == {"peer sent no certificates": 1,
                                    "invalid peer certificate: certificate expired": 1}
