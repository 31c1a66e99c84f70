"""The agent's one per-link budget: features, status and coordination together.

Everything an agent puts on ``uav/<i>/features``, ``uav/<i>/status`` and ``uav/<i>/coord``
reaches each subscribed neighbour over that neighbour's own session, so every directed
vehicle link carries all three streams. :func:`agent_link_budget` sizes one
:class:`protocol.budget.LinkBudget` for a vehicle of a mission:

- overhead: keep-alives (at the launcher's short link lease) plus one TCP ACK per message
  the neighbour sends us (the neighbour
  runs the same policy: at most the camera rate of frames, 2 status and 3 coordination
  messages per second);
- control reserve: 2 status messages per second of the largest report a vehicle sends
  (an entry for every vehicle within two hops of the sensing graph — its own fixes and the
  second-hop ones —, six failsafes on) and 3 coordination messages per second (a gridlock
  round each second: bid, proposal, claim) of the largest bid (an entry per neighbour);
- features: the rest (the frame planner's budget).

A status or coordination message that does not fit is held back and sent when it fits
(counted in ``LinkBudget.refused``); the bucket never lets any window exceed the budget.
"""

from __future__ import annotations

import numpy as np

from protocol import coord
from protocol.budget import LinkBudget
from protocol.messages import AgentPhase, AgentReport
from protocol.mission import Mission
from protocol.zenoh_config import LINK_LEASE_MS

#: status messages per second (the shell publishes every 0.5 s)
STATUS_HZ = 2.0
#: coordination messages per second budgeted (one gridlock round per second: 3 messages)
COORD_PER_S = 3.0
#: failsafes a report is sized for: six names of 16 characters (today's names are shorter
#: and at most three are on at once; a larger report waits for tokens, never overspends)
_FAILSAFES = tuple(f"failsafe_name_{k:02d}" for k in range(6))


def largest_status_bytes(n_entries: int) -> int:
    """Encoded size (bytes) of the largest agent report with ``n_entries`` neighbour
    entries and as many clock echoes (``agent.clock_sync``; extreme field values, six
    failsafes on)."""
    big = 10**7
    entries = tuple((i, big, 1000, -big, -big, -3142) for i in range(max(0, n_entries)))
    echoes = tuple((i, 0xFFFF, 0xFFFF) for i in range(max(0, n_entries)))
    rep = AgentReport(2**31 - 1, 2**62, 2**62, AgentPhase.FORMATION, _FAILSAFES, 12345.678,
                      2**31 - 1, 0.123456, -3.14159, True, "resolving", 12.345678, entries,
                      tx_bps=123456.789, rx_bps=123456.789, rejects=2**31 - 1,
                      velocity_cmps=(-10**5, -10**5), slot=2**31 - 1,
                      clock=(-(2**62), -10**9, echoes))
    return len(rep.encode())


def largest_coord_bytes(n_entries: int) -> int:
    """Encoded size (bytes) of the largest coordination message: a bid with ``n_entries``
    partners."""
    top = coord.MAX_AGENTS - 1
    bid = coord.SwapBid(sender=top, round=2**31 - 1, epoch=2**31 - 1, slot=top,
                        entries=tuple((i, -1.2345678e9, 1.2345678e9)
                                      for i in range(max(1, n_entries))))
    return len(coord.encode(bid))


def agent_link_budget(mission: Mission, *, tls: bool = True) -> LinkBudget:
    """The per-link budget of any vehicle of ``mission`` (module docstring); ``tls``: count
    TLS records (the secure default; over-counts by one record header per message when a
    run is insecure)."""
    adj = mission.formation.adjacency().astype(int)
    two_hops = ((adj + adj @ adj) > 0) & ~np.eye(len(adj), dtype=bool)
    budget = float(mission.link.budget_bytes_per_s)
    probe = LinkBudget(budget, control_bytes_per_s=0.0, tls=tls)
    status_w = probe.wire(largest_status_bytes(int(two_hops.sum(axis=1).max())))
    coord_w = probe.wire(largest_coord_bytes(int(adj.sum(axis=1).max())))
    rate_hz = max(v.camera.rate_hz for v in mission.vehicles)
    overhead = LinkBudget.agent_overhead(rate_hz + STATUS_HZ + COORD_PER_S, tls=tls,
                                         lease_ms=LINK_LEASE_MS)
    return LinkBudget(budget, control_bytes_per_s=STATUS_HZ * status_w + COORD_PER_S * coord_w,
                      overhead_bytes_per_s=overhead, tls=tls)
