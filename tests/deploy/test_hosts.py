"""Host maps and the router's access control (issue 13): the default map is today's one
host, endpoints follow the mission's port convention, the launcher's flags per topology,
and the rules a router enforces per role."""

from __future__ import annotations

from deploy.hosts import default_host_map, spread_host_map
from deploy.launch import zenoh_flags as loopback_flags
from deploy.multihost import HostRun, loopback_map, zenoh_flags
from protocol.keys import FleetKeys
from protocol.mission import load_mission
from protocol.security import (
    client_access_control,
    fleet_roles,
    process_config,
    router_access_control,
)


def _rules(section: dict, subject: str) -> dict[tuple[str, str], list[str]]:
    pol = next(p for p in section["policies"] if p["subjects"] == [subject])
    by_id = {r["id"]: r for r in section["rules"]}
    return {(by_id[i]["flows"][0], by_id[i]["messages"][0]): by_id[i]["key_exprs"]
            for i in pol["rules"]}


def test_default_host_map_is_one_host_with_the_missions_endpoints() -> None:
    m = load_mission("triangle3")
    hm = default_host_map(m).check(m)
    assert len(hm.hosts) == 1 and hm.topology == "mesh"
    net = m.network
    assert hm.endpoint(m, "ground") == net.ground_endpoint
    assert hm.endpoint(m, "vehicle-2") == net.vehicle_endpoint(2)
    assert hm.endpoint(m, "sim") == net.sim_endpoint
    names = ["sim", "ground", "agent0", "agent1", "agent2", "profiler"]
    # the same mesh flags as the one-host launcher gives (order of connects aside)
    for n in names:
        a, b = zenoh_flags(m, hm, n, names, netns=False), loopback_flags(m, n, names)
        assert a[:4] == b[:4] and sorted(a[4:]) == sorted(b[4:])


def test_flags_per_topology_over_namespaces() -> None:
    m = load_mission("triangle3")
    names = ["sim", "profiler", "ground", "agent0", "agent1", "agent2"]  # start order
    mesh = spread_host_map(m, "mesh").check(m)
    sim = zenoh_flags(m, mesh, "sim", names, netns=True)
    ground = zenoh_flags(m, mesh, "ground", names, netns=True)
    agent = zenoh_flags(m, mesh, "agent1", names, netns=True)
    # the simulator listens on the sim network, where every other process reaches it; it
    # dials nobody; any other pair is dialled once, by the process started earlier
    assert sim[sim.index("--listen") + 1] == "tcp/172.31.0.1:7552"
    assert "--connect" not in sim
    assert [ground[i + 1] for i, f in enumerate(ground) if f == "--connect"] == [
        "tcp/172.31.0.1:7552", "tcp/10.213.0.10:7450", "tcp/10.213.0.11:7451",
        "tcp/10.213.0.12:7452"]
    assert "tcp/172.31.0.1:7552" in agent and "tcp/10.213.0.12:7452" in agent
    assert "tcp/10.213.0.10:7450" not in agent  # agent0 dials agent1
    assert agent[agent.index("--listen") + 1] == "tcp/10.213.0.11:7451"
    star = spread_host_map(m, "router").check(m)
    assert zenoh_flags(m, star, "agent1", names + ["router"], netns=True) == [
        "--mode", "client", "--connect", "tcp/10.213.0.1:7553"]
    assert zenoh_flags(m, star, "router", names + ["router"], netns=True) == [
        "--mode", "router", "--listen", "tcp/10.213.0.1:7553"]
    lo = loopback_map(star, m)
    assert {h.address for h in lo.hosts} == {"127.0.0.1"}
    desc = HostRun(star).describe(["router", "sim", "agent0"])
    assert desc["hosts"] == 2 and desc["topology"] == "router"


def test_router_rules_say_who_may_say_what() -> None:
    m = load_mission("triangle3")
    k = FleetKeys.for_fleet(m.fleet)
    specs = fleet_roles(m)
    acl = router_access_control(specs)
    assert acl["default_permission"] == "deny"
    v1 = _rules(acl, "vehicle-1")
    # what vehicle 1 may put through the router: its own keys only
    assert set(v1[("ingress", "put")]) <= set(specs["vehicle-1"].puts)
    assert k.features(2) not in v1[("ingress", "put")]
    # what the router forwards to it: its neighbours' features, the ground's command
    assert k.features(0) in v1[("egress", "put")] and k.command in v1[("egress", "put")]
    assert k.features(1) not in v1[("egress", "put")]
    g = _rules(acl, "ground")
    assert g[("ingress", "put")] == [k.command, k.ground_status]
    # a client allows the router its whole exchange, and nothing else
    c = client_access_control("vehicle-1", specs)
    assert [s["id"] for s in c["subjects"]] == ["router"]
    assert k.features(1) in _rules(c, "router")[("egress", "put")]
    conf = process_config("router", specs, "ca.pem", "r.pem", "r.key",  # type: ignore[arg-type]
                          ["tcp/10.0.0.1:7553"], [], "router", "router")
    assert conf["mode"] == "router" and conf["listen"]["endpoints"] == ["tls/10.0.0.1:7553"]


def test_bundle_mesh_dials_each_pair_once() -> None:
    """A host map's mesh (deploy bundles): every pair of processes has exactly one
    dialler, and the simulator is dialled by everyone."""
    m = load_mission("grid9")
    hm = spread_host_map(m, "mesh").check(m)
    procs = list(hm.processes())
    dials = {p: set(hm.connect_of(m, p)) for p in procs}
    for i, a in enumerate(procs):
        for b in procs[i + 1:]:
            a_dials_b = hm.endpoint(m, b) in dials[a]
            b_dials_a = hm.endpoint(m, a) in dials[b]
            assert a_dials_b != b_dials_a, (a, b)
            if "sim" in (a, b):
                other = b if a == "sim" else a
                assert hm.endpoint(m, "sim") in dials[other], f"{other} dials the simulator"
    assert not dials["sim"]
