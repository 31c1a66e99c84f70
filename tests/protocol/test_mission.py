"""Shared contracts: mission file validation and loading, key expressions, CLI dispatch,
frame conventions (camera mounts, angle wrap) and the formation-error metric."""

from __future__ import annotations

import copy
import json
import math
from dataclasses import replace
from pathlib import Path

import jsonschema
import numpy as np
import pytest
import yaml

from deploy.cli import main as cli_main
from deploy.mission import SCHEMA_FILE, SCHEMA_MODELINE, schema_text
from protocol.formation import formation_error
from protocol.geometry import LEVEL_TO_SHAPE, euler_to_rotation, mount_rotation, rot2, wrap_pi
from protocol.keys import FleetKeys
from protocol.mission import (
    EXIT_BAD_MISSION,
    MISSIONS_DIR,
    MissionError,
    load_mission,
    load_mission_or_report,
    parse_mission,
    resolve_mission_path,
)


def _doc(name: str = "triangle3") -> dict:
    return yaml.safe_load(resolve_mission_path(name).read_text())


@pytest.mark.parametrize("name", ["triangle3", "grid9"])
def test_bundled_missions_load(name: str) -> None:
    m = load_mission(name)
    assert m.n == len(m.formation.shape)
    assert m.formation.adjacency().sum() == 2 * len(m.formation.edges)
    again = parse_mission(m.to_dict())
    assert again.formation == m.formation and again.vehicles == m.vehicles


@pytest.mark.parametrize(
    ("mutate", "needle"),
    [
        (lambda d: d["vehicles"][1]["camera"].update(hfov_deg=200), "vehicles[1].camera.hfov_deg"),
        (lambda d: d["flight"].update(altitude_m=float("nan")), "flight.altitude_m"),
        (lambda d: d["flight"].update(altitde_m=3), "flight.altitde_m: unknown field"),
        (lambda d: d["formation"].update(shape=[[0, 0], [0, 0], [1, 1]]), "formation.shape[1]"),
        (lambda d: d["formation"].update(graph=[[0, 1]]), "agent 2 has no neighbour"),
        (lambda d: d["formation"].update(graph=[[0, 5]]), "formation.graph[0][1]"),
        (lambda d: d.update(fileversion=7), "fileversion"),
        (lambda d: d["vehicles"].pop(), "vehicles: has 2 vehicles"),
        (lambda d: d.update(fleet="a/b"), "fleet"),
        (lambda d: d["network"].update(listen_base="nowhere"), "network.listen_base"),
        (lambda d: d["sim"].update(spawn=[[0, 0]]), "sim.spawn"),
    ],
)
def test_bad_mission_names_field(mutate, needle: str) -> None:
    d = copy.deepcopy(_doc())
    mutate(d)
    with pytest.raises(MissionError, match=None) as info:
        parse_mission(d)
    assert needle in str(info.value)


def test_every_problem_is_listed_after_the_first() -> None:
    d = copy.deepcopy(_doc())
    d["flight"]["altitude_m"] = -1
    d["vehicles"][2]["camera"]["mount"] = "up"
    with pytest.raises(MissionError) as info:
        parse_mission(d)
    msg = str(info.value)
    assert msg.startswith("flight.altitude_m: must be >= 1, got -1")
    assert "vehicles[2].camera.mount: must be one of 'down', 'forward' or 'pitch', got 'up'" \
        in msg


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d["vehicles"][0]["camera"].update(width="320"),
         "vehicles[0].camera.width: must be a number, got '320'"),
        (lambda d: d["vehicles"][0]["camera"].update(width=True),
         "vehicles[0].camera.width: must be a number, got True"),
        (lambda d: d["vehicles"][0]["camera"].update(width=320.5),
         "vehicles[0].camera.width: must be an integer, got 320.5"),
        (lambda d: d["network"].update(multicast_scouting="yes"),
         "network.multicast_scouting: must be true or false, got 'yes'"),
        (lambda d: d["formation"].update(edges=[[0, 1]]),
         "formation.edges: unknown field (allowed: dim, graph, leader, shape, steer, switching)"),
        (lambda d: d["formation"].update(graph=[[0, 0], [1, 2]]),
         "formation.graph[0]: self-loop on agent 0"),
        (lambda d: d["vehicles"][0].update(mavlink="http://x"),
         "vehicles[0].mavlink: unsupported MAVLink URL 'http://x'"),
        (lambda d: d["vehicles"][1].update(id=2),
         "vehicles[1].id: vehicles must be listed in id order 0..2, got 2"),
        (lambda d: d.pop("name"), "name: is required"),
        (lambda d: d.update(source="x.yaml"), "source: unknown field (allowed: fileversion, "),
        (lambda d: d["flight"].update(safety_radius_m=0.4),
         "flight.safety_radius_m: must exceed twice flight.body_radius_m"),
        (lambda d: d.update(security={"insecure": 1}),
         "security.insecure: must be true or false, got 1"),
        (lambda d: d.update(security={"command_window_s": 0}),
         "security.command_window_s: must be > 0, got 0"),
        (lambda d: d.update(security={"key": "k"}),
         "security.key: unknown field (allowed: command_window_s, insecure, keys)"),
    ],
)
def test_bad_mission_messages(mutate, message: str) -> None:
    d = copy.deepcopy(_doc())
    mutate(d)
    with pytest.raises(MissionError) as info:
        parse_mission(d)
    assert str(info.value).startswith(message), str(info.value)


def test_vehicle_id_and_url_default_from_position_and_port_base() -> None:
    d = copy.deepcopy(_doc())
    d["vehicles"] = [{}, {"camera": {"mount": "forward"}}, {"id": 2}]
    d["sim"]["mavlink_port_base"] = 15000
    m = parse_mission(d)
    assert [v.id for v in m.vehicles] == [0, 1, 2]
    assert [v.mavlink for v in m.vehicles] == [f"udpin://0.0.0.0:{15000 + i}" for i in range(3)]
    assert m.vehicles[1].camera.mount == "forward" and m.vehicles[0].camera.mount == "down"


def test_security_section_optional_and_keys_relative_to_the_file(tmp_path: Path) -> None:
    m = load_mission("triangle3")
    assert (m.security.keys, m.security.insecure, m.security.command_window_s) == \
        (None, False, 5.0)
    assert m.keys_dir is None
    d = copy.deepcopy(_doc())
    d["security"] = {"keys": "fleetkeys", "command_window_s": 2.5}
    (tmp_path / "sub").mkdir()
    path = tmp_path / "sub" / "m.yaml"
    path.write_text(yaml.safe_dump(d))
    m = load_mission(path)
    assert m.security.keys == "fleetkeys" and m.security.command_window_s == 2.5
    assert m.keys_dir == (tmp_path / "sub" / "fleetkeys").resolve()
    # a copy of the file written elsewhere (the launcher's run folder) still finds the keys
    copied = parse_mission(yaml.safe_load(yaml.safe_dump(m.to_dict())), source="/else/m.yaml")
    assert copied.keys_dir == m.keys_dir and copied.security.command_window_s == 2.5
    assert parse_mission(_doc() | {"security": {"insecure": True}}).security.insecure


def test_mission_objects_stay_frozen_dataclasses() -> None:
    m = load_mission("triangle3")
    moved = replace(m, sim=replace(m.sim, spawn=((0.0, 0.0), (3.0, 0.0), (6.0, 0.0))))
    assert moved.sim.spawn[1] == (3.0, 0.0) and moved.formation == m.formation
    with pytest.raises(AttributeError):
        m.name = "x"  # type: ignore[misc]
    assert parse_mission(m.to_dict(), source=m.source) == m
    assert m.to_dict() == parse_mission(json.loads(json.dumps(m.to_dict()))).to_dict()


def _schema_validator() -> jsonschema.Draft202012Validator:
    schema = json.loads(schema_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def test_schema_validates_every_bundled_mission_and_is_shipped(capsys) -> None:
    validator = _schema_validator()
    bundled = sorted(MISSIONS_DIR.glob("*.yaml"))
    assert len(bundled) >= 4
    for path in bundled:
        text = path.read_text()
        assert text.splitlines()[0] == SCHEMA_MODELINE, path.name  # editors find the schema
        errors = [e.message for e in validator.iter_errors(yaml.safe_load(text))]
        assert errors == [], (path.name, errors)
        validator.validate(json.loads(json.dumps(load_mission(path).to_dict())))  # normalised
    assert SCHEMA_FILE.read_text() == schema_text(), "regenerate: swarmsight mission " \
        "--write-schema deploy/missions/mission.schema.json"
    assert cli_main(["mission", "--schema"]) == 0
    assert json.loads(capsys.readouterr().out) == json.loads(schema_text())


@pytest.mark.parametrize(
    "mutate",
    [
        lambda d: d["vehicles"][1]["camera"].update(hfov_deg=200),
        lambda d: d["flight"].update(altitde_m=3),
        lambda d: d.update(fileversion=7),
        lambda d: d.update(fleet="a/b"),
        lambda d: d["network"].update(listen_base="nowhere"),
        lambda d: d["formation"].update(graph="ring"),
        lambda d: d["formation"].update(dim=4),
        lambda d: d["vehicles"][0]["camera"].update(mount="up"),
        lambda d: d["vehicles"][0]["camera"].update(width="320"),
        lambda d: d["sim"].update(spawn="circle"),
        lambda d: d["sim"].update(wind_mps=[1, 2, 3]),
        lambda d: d.pop("formation"),
        lambda d: d.update(security={"insecure": "no"}),
        lambda d: d.update(source="x"),
    ],
)
def test_schema_rejects_bad_missions_the_parser_rejects(mutate) -> None:
    d = copy.deepcopy(_doc())
    mutate(d)
    with pytest.raises(MissionError):
        parse_mission(d)
    assert list(_schema_validator().iter_errors(d)), d


def test_mission_not_a_mapping() -> None:
    with pytest.raises(MissionError):
        parse_mission([1, 2, 3])


def test_load_mission_or_report_prints_and_returns_none(tmp_path, capsys) -> None:
    assert EXIT_BAD_MISSION == 2  # every process CLI exits with it on a bad mission
    assert load_mission_or_report("triangle3", "prog") == load_mission("triangle3")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\nformation: {shape: [[0, 0]], graph: complete}\nvehicles: []\n")
    assert load_mission_or_report(bad, "swarmsight sim") is None
    err = capsys.readouterr().err
    assert err.startswith("swarmsight sim: invalid mission: ")
    assert load_mission_or_report(tmp_path / "missing.yaml", "p") is None
    assert "p: invalid mission" in capsys.readouterr().err


def test_keys_are_versioned_and_parse_back() -> None:
    k = FleetKeys.for_fleet("demo")
    assert k.features(3) == "swarmsight/demo/@v1/uav/3/features"
    assert FleetKeys.parse_uav_key(k.features(3)) == (3, "features")
    assert FleetKeys.parse_uav_key(k.sim_camera(3)) is None
    with pytest.raises(ValueError):
        FleetKeys.for_fleet("bad/fleet")


def test_key_builders_and_parsers_agree() -> None:
    k = FleetKeys.for_fleet("demo")
    for build, stream in ((k.features, "features"), (k.status, "status"), (k.coord, "coord"),
                          (k.ack, "ack")):
        for vid in (0, 7, 65535):
            key = build(vid)
            assert key == f"swarmsight/demo/@v1/uav/{vid}/{stream}"
            assert FleetKeys.parse_uav_key(key) == (vid, stream)
    for key in (k.ground_status, k.command, k.gains(3), k.alive_uav(3), k.sim_clock,
                k.sim_camera(2, 1), "swarmsight/demo/@v1/uav/x/status",
                "swarmsight/demo/@v1/uav/4"):
        assert FleetKeys.parse_uav_key(key) is None, key
    assert k.uav_all("status") == "swarmsight/demo/@v1/uav/*/status"
    assert k.uav_all("ack") == "swarmsight/demo/@v1/uav/*/ack"
    for bad in ("", "a/b", "*", "st atus", "@v2"):
        with pytest.raises(ValueError):
            k.uav_all(bad)
    assert FleetKeys.parse_trailing_id(k.alive_uav(12)) == 12
    assert FleetKeys.parse_trailing_id(k.gains(0)) == 0
    assert FleetKeys.parse_trailing_id(k.alive_uav_all) is None  # the wildcard
    assert FleetKeys.parse_trailing_id(k.alive_ground) is None
    assert FleetKeys.parse_trailing_id("swarmsight/demo/@v1/alive/uav/-1") is None
    assert FleetKeys.parse_trailing_id("swarmsight/demo/@v1/ground/gains/") is None
    assert k.alive_profiler == "swarmsight/demo/@v1/alive/profiler"


def test_cli_lists_commands(capsys) -> None:
    assert cli_main([]) == 0
    assert "sim" in capsys.readouterr().out
    assert cli_main(["no-such-command"]) == 2
    assert cli_main(["mission", "triangle3"]) == 0


def test_mount_rotation_axes() -> None:
    down = mount_rotation(90.0)
    np.testing.assert_allclose(down[:, 2], [0, 0, 1], atol=1e-12)  # optical axis = body down
    fwd = mount_rotation(0.0)
    np.testing.assert_allclose(fwd[:, 2], [1, 0, 0], atol=1e-12)
    for R in (down, fwd, mount_rotation(30.0), euler_to_rotation(0.1, -0.2, 2.0)):
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)


def test_euler_rotation_and_level_rotation_known_answers() -> None:
    # yaw 90 deg (facing east): body forward is east, body right is south
    R = euler_to_rotation(0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(R[:, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(R[:, 1], [-1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(rot2(math.pi / 2) @ [1.0, 0.0], [0, 1], atol=1e-12)
    np.testing.assert_allclose(rot2(0.3), euler_to_rotation(0.0, 0.0, 0.3)[:2, :2], atol=1e-12)
    assert np.array_equal(LEVEL_TO_SHAPE * LEVEL_TO_SHAPE, [1.0, 1.0])  # its own inverse


def test_wrap_pi_half_open_interval_and_arrays() -> None:
    assert wrap_pi(0.0) == 0.0
    assert wrap_pi(math.pi) == -math.pi  # [-pi, pi): +pi maps to -pi
    assert wrap_pi(-math.pi) == -math.pi
    assert wrap_pi(1.5 * math.pi) == pytest.approx(-0.5 * math.pi)
    assert wrap_pi(-1.5 * math.pi) == pytest.approx(0.5 * math.pi)
    assert wrap_pi(10 * math.pi + 0.1) == pytest.approx(0.1)
    assert wrap_pi(-7.0) == pytest.approx(-7.0 + 2 * math.pi)
    a = np.linspace(-20.0, 20.0, 401)
    w = wrap_pi(a)
    assert isinstance(w, np.ndarray) and w.shape == a.shape
    assert np.all((w >= -math.pi) & (w < math.pi))
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert [wrap_pi(float(x)) for x in a] == w.tolist()  # scalars and arrays agree exactly


SQUARE = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])


def test_formation_error_perfect_similarity_copy_is_zero() -> None:
    th, scale, shift = 0.7, 3.5, np.array([40.0, -12.0])
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    rng = np.random.default_rng(3)
    for shape in (SQUARE, rng.normal(size=(9, 2)) * 10):
        assert formation_error(shape, shape) == pytest.approx(0.0, abs=1e-12)
        copy_ = scale * shape @ R.T + shift
        assert formation_error(copy_, shape) == pytest.approx(0.0, abs=1e-12)
        # a third column (altitude) is ignored
        assert formation_error(np.column_stack([copy_, np.arange(len(shape))]), shape) == \
            pytest.approx(0.0, abs=1e-12)


def test_formation_error_known_perturbations() -> None:
    # a zero-mean perturbation orthogonal to the similarities of the shape leaves the fit at
    # the identity: error = rms(d) / rms(shape + d) = eps / sqrt(1 + eps^2) here
    eps = 0.1
    d = eps * np.array([[1.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [-1.0, 0.0]])
    expected = eps / math.sqrt(1 + eps ** 2)
    assert formation_error(SQUARE + d, SQUARE) == pytest.approx(expected, rel=1e-12)
    # scale-, rotation- and translation-free, normalised by the *measured* points
    th = -1.1
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    assert formation_error(0.2 * (SQUARE + d) @ R.T + [7.0, 3.0], SQUARE) == \
        pytest.approx(expected, rel=1e-12)
    assert formation_error(SQUARE + d, 5.0 * SQUARE) == pytest.approx(expected, rel=1e-12)
    # a mirror image is not a similarity: the complex fit gives a = 0.6 + 0.4i here
    tri = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    assert formation_error(tri * [1.0, -1.0], tri) == pytest.approx(math.sqrt(0.48), rel=1e-12)


def test_formation_error_degenerate_inputs() -> None:
    tri = np.array([[0.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    assert math.isnan(formation_error(tri[:1], tri[:1]))  # fewer than 2 points
    assert math.isnan(formation_error(tri[:2], tri))  # counts disagree
    assert math.isnan(formation_error(np.array([[0.0, 0.0], [np.nan, 0.0], [0.0, 1.0]]), tri))
    assert math.isnan(formation_error(np.array([[0.0, 0.0], [np.inf, 0.0], [0.0, 1.0]]), tri))
    assert math.isnan(formation_error(tri, np.zeros((3, 2))))  # desired points coincide
    assert formation_error(np.ones((3, 2)), tri) == 1.0  # measured points coincide
    assert formation_error(tri[:2], tri[:2] * 3) == pytest.approx(0.0, abs=1e-12)  # any 2 fit
