"""Foundation: mission file validation, key expressions, CLI dispatch, camera mounts."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml

from agent.camera import euler_to_rotation, mount_rotation
from deploy.cli import main as cli_main
from deploy.mission import MissionError, load_mission, parse_mission, resolve_mission_path
from protocol.keys import FleetKeys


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


def test_mission_not_a_mapping() -> None:
    with pytest.raises(MissionError):
        parse_mission([1, 2, 3])


def test_keys_are_versioned_and_parse_back() -> None:
    k = FleetKeys.for_fleet("demo")
    assert k.features(3) == "swarmsight/demo/@v1/uav/3/features"
    assert FleetKeys.parse_uav_key(k.features(3)) == (3, "features")
    assert FleetKeys.parse_uav_key(k.sim_camera(3)) is None
    with pytest.raises(ValueError):
        FleetKeys.for_fleet("bad/fleet")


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
