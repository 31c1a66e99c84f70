"""Fixtures shared by the tests of every package.

- ``free_port``: a function returning a free TCP port on loopback (tests send traffic only
  to 127.0.0.1 or to namespaces they create themselves);
- ``zenoh_pair``: two real Zenoh peers on loopback (``listener``, ``connector``) with
  explicit endpoints, multicast scouting and shared memory off, closed afterwards;
- ``grid9_design``: the SDP gains of the bundled ``grid9`` mission (designed once per run);
- ``gl_reason`` (``gl_capability()``): why this machine cannot make an OpenGL context (None
  when it can). GL tests skip naming that missing capability, and only then: once a
  context can be made, a GL renderer failure is a test failure.
"""

from __future__ import annotations

import functools
import os
import socket
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from ground.gains import design_gains
from protocol.gains_file import GainDesign
from protocol.mission import load_mission
from protocol.transport import ZenohTransport
from protocol.zenoh_config import ZenohSettings


@functools.cache
def gl_capability() -> str | None:
    """None if a headless OpenGL 3.3 context (moderngl over EGL) can be created here, else the
    reason it cannot (the capability a GL test needs)."""
    try:
        import moderngl
    except ImportError as exc:
        return f"moderngl not importable: {exc}"
    try:
        ctx = moderngl.create_context(standalone=True, backend="egl", require=330)
    except Exception as exc:  # the probe's only job: no EGL device, no driver
        return f"no EGL/OpenGL 3.3 context: {type(exc).__name__}: {exc}"
    ctx.release()
    return None


@functools.cache
def capture_capability() -> str | None:
    """None if loopback packets can be captured here (tcpdump installed, root), else the
    reason they cannot (the capability a real-bytes test needs; ``.ci/run`` installs it)."""
    import os
    import shutil

    if shutil.which("tcpdump") is None:
        return "tcpdump is not installed"
    if os.geteuid() != 0:
        return "packet capture needs root"
    return None


@pytest.fixture(scope="session")
def gl_reason() -> str | None:
    """:func:`gl_capability` as a fixture (None: GL contexts can be made here)."""
    return gl_capability()


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture()
def free_port() -> Callable[[], int]:
    """Call it for a free loopback TCP port (a new one per call)."""
    return _free_tcp_port


def _bindable(port: int, kind: int) -> bool:
    with socket.socket(socket.AF_INET, kind) as s:
        try:
            s.bind(("127.0.0.1" if kind == socket.SOCK_STREAM else "0.0.0.0", port))
        except OSError:
            return False
    return True


def free_port_offset(mission: str, default: int, env: str = "SWARMSIGHT_E2E_PORT_OFFSET"
                     ) -> int:
    """A ``--port-offset`` for a launched end-to-end swarm of ``mission`` under which every
    port it will use is free now: the Zenoh endpoints (``listen_base`` + 0..110, TCP), the
    vehicles' MAVLink ports and the GCS port (UDP) and the dashboard (TCP). Tried from
    ``default`` upwards in steps of 150 (a mission's ports span ~110), so that a test does
    not share ports with a swarm another run has on this host (two e2e runs collided that
    way). With ``env`` set: that offset, as given."""
    from deploy.launch import LaunchOptions, effective_mission
    from deploy.recording import DEFAULT_DASHBOARD_PORT

    if os.environ.get(env):
        return int(os.environ[env])
    for offset in range(default, default + 150 * 60, 150):
        m = effective_mission(LaunchOptions(mission=mission, port_offset=offset))
        base = int(m.network.listen_base.rsplit(":", 1)[1])
        udp = [int(v.mavlink.rsplit(":", 1)[1]) for v in m.vehicles]
        if m.sim.gcs_mavlink:
            udp.append(int(m.sim.gcs_mavlink.rsplit(":", 1)[1]))
        tcp = [*range(base, base + 111), DEFAULT_DASHBOARD_PORT + offset]
        if all(_bindable(p, socket.SOCK_STREAM) for p in tcp) and \
                all(_bindable(p, socket.SOCK_DGRAM) for p in udp):
            return offset
    raise RuntimeError(f"no free port offset for {mission} from {default}")


@pytest.fixture()
def zenoh_pair() -> Iterator[tuple[ZenohTransport, ZenohTransport]]:
    """``(listener, connector)``: two real Zenoh sessions connected over loopback TCP."""
    endpoint = f"tcp/127.0.0.1:{_free_tcp_port()}"
    a = ZenohTransport(ZenohSettings(listen=(endpoint,)))
    try:
        b = ZenohTransport(ZenohSettings(connect=(endpoint,)), seed=3)
    except Exception:
        a.close()
        raise
    try:
        yield a, b
    finally:
        b.close()
        a.close()


@pytest.fixture(scope="session")
def grid9_design() -> GainDesign:
    """Gains of the bundled grid9 mission (its shape and sensing graph)."""
    f = load_mission("grid9").formation
    return design_gains(np.array(f.shape, dtype=float), f.adjacency())
