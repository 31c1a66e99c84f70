"""Gridlock resolution by agreed formation-slot swaps (pure: no sockets, no clocks).

Why swaps, and why they terminate
---------------------------------
The formation law is the gradient flow of ``V(q) = -1/2 q^T A q`` (plus the fixed-scale
term), with ``A`` indexed by formation *slot*. Rotating commands by at most 90 degrees or
stopping never increases ``V``, but it can leave the team stuck where agents block each
other (gridlock). Two agents ``i`` and ``j`` in slots ``s`` and ``r`` that exchange slots
change ``V`` by exactly (``V`` is quadratic)

    dV_ij = (u_j - u_i) . d_ij + 1/2 |d_ij|^2 (abar_s + abar_r + 2 a_sr),

with ``d_ij = q_j - q_i``, ``u`` the unsaturated formation term ``sum A q`` of each agent,
``abar_s`` the real part of ``-A_ss`` and ``a_sr`` the real part of ``A_sr``. Each half is
computable by one agent in its own frame from what it measures: agent i knows
``h_i(j) = -u_i . q_j^i`` and ``|q_j^i|^2``; agent j knows ``h_j(i)``; dot products and norms
do not depend on the unknown headings. So ``dV_ij = h_i(j) + h_j(i) + 1/2 mean(|d|^2)
(abar_s + abar_r + 2 a_sr)`` once the two exchange their halves, and both compute the same
number from the same two messages.

A swap is made only when ``dV_ij < -margin``, the pair is *mutually best* (each is the
other's lowest-``dV`` partner, so no agent is in two swaps), and no *interfering* mutual
pair (one holding a slot equal or adjacent to one of theirs) has a lower cost. Pairs that
do not interfere have no cross term in ``V``, so concurrent swaps lower ``V`` by the sum of
their costs: every swap round lowers ``V`` by at least ``margin`` (the best pair always
goes), motion never raises it, so only finitely many swaps happen (no cycling), and between
swaps the +-90 degree convergence argument holds unchanged. Caveats, stated plainly: the
argument is exact for the scale-free law; with the fixed-scale term on, the Lyapunov
function is ``V + W`` and a swap can raise ``W`` (no proof of termination there: the
benchmark measures it); with noisy measurements the computed ``dV`` is an estimate (the
margin absorbs small errors); and at a finite control rate the +-90 degree argument needs
``gain * scale * lambda_max(-A) * dt`` well below ``2 cos(theta)``.

Gains for a permuted assignment: the ground station hands every agent the *whole* gains
file (``protocol.gains_file.dumps_gains``: a few hundred bytes for nine agents), so after a swap an
agent simply applies the row of its new slot, and the permutation is consistent because
each agent announces its own slot.

Protocol (messages in ``protocol.coord``; every ``period_s`` seconds, a round):
1. each agent broadcasts a :class:`~protocol.coord.SwapBid` with its slot, an assignment
   epoch and, for each candidate partner in range, ``(partner, h, |d|^2)``;
2. having the bids of its candidates, an agent computes ``dV`` for each and broadcasts a
   :class:`~protocol.coord.SwapPropose` naming its best partner (or none);
3. two agents that proposed to each other for the same round, and see no interfering
   mutual pair of that round with a lower cost, swap slots and broadcast a
   :class:`~protocol.coord.SlotClaim` (agent, slot, epoch). Everyone keeps the latest claim
   per agent (higher epoch wins) as the team's slot map; a claim also moves the previous
   holder of that slot, so one received claim of a pair is enough for consistency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from protocol.coord import SlotClaim, SwapBid, SwapPropose, f32
from protocol.gains_file import GainDesign


def slot_matrices(design: GainDesign) -> tuple[np.ndarray, np.ndarray]:
    """Complex ``(n, n)`` slot gain matrix ``a + i b`` (zero diagonal and non-edges) and the
    real ``(n,)`` ``abar`` (real part of ``-A_ss``) used by the swap cost (horizontal part)."""
    n, d = design.n, design.dim
    Ac = np.zeros((n, n), dtype=complex)
    for (i, j), g in zip(design.edges, design.edge_gains, strict=True):
        Ac[i, j] = g[0] + 1j * g[1]
        Ac[j, i] = g[0] - 1j * g[1]
    abar = np.array([-design.A[d * s, d * s] for s in range(n)])
    return Ac, abar


def half_cost(u_formation: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """``h = -u . q`` for each candidate: ``u_formation`` ``(..., 2)`` (the agent's
    unsaturated formation term), ``rel`` ``(..., k, 2)`` partner positions (same frame)."""
    return -np.einsum("...d,...kd->...k", u_formation, rel)


def pair_cost(h_ij: np.ndarray, h_ji: np.ndarray, d2_ij: np.ndarray, d2_ji: np.ndarray,
              slot_i: np.ndarray, slot_j: np.ndarray, Ac: np.ndarray, abar: np.ndarray
              ) -> np.ndarray:
    """``dV`` of swapping the slots of i and j (arrays broadcast together)."""
    quad = abar[slot_i] + abar[slot_j] + 2.0 * Ac[slot_i, slot_j].real
    return h_ij + h_ji + 0.25 * (d2_ij + d2_ji) * quad


def mutual_best(dv: np.ndarray, candidate: np.ndarray, margin: float) -> np.ndarray:
    """Partner of each agent in the agreed swaps, or -1. ``dv`` ``(..., n, n)`` symmetric
    swap costs, ``candidate`` bool ``(..., n, n)`` symmetric. Pure and vectorised."""
    n = dv.shape[-1]
    cost = np.where(candidate & (dv < -margin), dv, np.inf)
    idx = np.arange(n)
    cost[..., idx, idx] = np.inf
    best = np.argmin(cost, axis=-1)
    has = np.isfinite(np.take_along_axis(cost, best[..., None], axis=-1)[..., 0])
    best = np.where(has, best, -1)
    back = np.take_along_axis(best, np.maximum(best, 0), axis=-1)
    mutual = has & (back == idx)
    return np.where(mutual, best, -1)


def non_interfering(partner: np.ndarray, dv: np.ndarray, slots: np.ndarray,
                    slot_adj: np.ndarray) -> np.ndarray:
    """Keep only mutual pairs that beat every *interfering* pair (vectorised).

    Two pairs interfere when a slot of one is equal or adjacent to a slot of the other:
    then their costs do not add (``V`` has a cross term). A pair is kept only if its ``dv``
    is lower than that of every interfering pair (ties: lower agent id), so the kept pairs
    are mutually non-interfering, their ``dv`` add exactly, and the best pair always stays.
    ``partner`` ``(..., n)`` from :func:`mutual_best`, ``dv`` ``(..., n, n)``, ``slots``
    ``(..., n)`` slot of each agent, ``slot_adj`` bool ``(n, n)``."""
    n = partner.shape[-1]
    has = partner >= 0
    pj = np.maximum(partner, 0)
    mydv = np.where(has, np.take_along_axis(dv, pj[..., None], axis=-1)[..., 0], np.inf)
    pid = np.where(has, np.minimum(np.arange(n), pj), n)
    close = slot_adj[slots[..., :, None], slots[..., None, :]] | np.eye(n, dtype=bool)
    # conf[a, b]: agent b is close to agent a or to a's partner.
    close_p = np.take_along_axis(close, pj[..., :, None].repeat(n, axis=-1), axis=-2)
    conf = (close | close_p) & has[..., :, None] & has[..., None, :]
    same = (np.arange(n)[:, None] == np.arange(n)[None, :]) | (pj[..., :, None] ==
                                                               np.arange(n)[None, :])
    conf &= ~same
    better = (mydv[..., None, :] < mydv[..., :, None]) | (
        (mydv[..., None, :] == mydv[..., :, None]) & (pid[..., None, :] < pid[..., :, None]))
    beaten = np.any(conf & better, axis=-1)
    keep = has & ~beaten
    keep = keep & np.take_along_axis(keep, pj, axis=-1)  # both ends agree
    return np.where(keep, partner, -1)


@dataclass
class GridlockMonitor:
    """Flags gridlock for one agent from its own avoidance outcomes (pure; time passed in).

    Gridlock: the agent has been avoiding (rotated or stopped) for at least ``fraction`` of
    the last ``window_s`` seconds, or stopped continuously for ``stop_s`` seconds, while its
    formation command is not negligible (``u_min`` m/s: an agent at its slot is not locked).
    For status reports and logs; the swap protocol runs regardless, because a swap that
    lowers ``V`` is worth making whether or not anyone is blocked yet.
    """

    window_s: float = 1.0
    fraction: float = 0.95
    stop_s: float = 3.0
    u_min: float = 0.05
    _hist: list[tuple[float, bool]] = field(default_factory=list)
    _stopped_since: float | None = None

    def update(self, t_s: float, avoiding: bool, stopped: bool, u_norm: float) -> bool:
        """Record one control step; returns whether the agent is gridlocked now."""
        if self._hist and t_s < self._hist[-1][0]:
            self._hist.clear()  # time went backwards: restart
        self._hist.append((t_s, bool(avoiding or stopped)))
        while self._hist and self._hist[0][0] < t_s - self.window_s:
            self._hist.pop(0)
        if stopped:
            self._stopped_since = t_s if self._stopped_since is None else self._stopped_since
        else:
            self._stopped_since = None
        if u_norm < self.u_min:
            return False
        span_ok = self._hist[0][0] <= t_s - self.window_s * 0.9
        frac = sum(a for _, a in self._hist) / len(self._hist)
        long_stop = self._stopped_since is not None and t_s - self._stopped_since >= self.stop_s
        return bool((span_ok and frac >= self.fraction) or long_stop)


# --------------------------------------------------------------------------- state machine


@dataclass
class SwapCoordinator:
    """One agent's side of the slot-swap protocol. Feed it messages and measurements; it
    returns the messages to publish. Time is passed in (seconds on a clock the team shares).

    ``agent_id``: this vehicle; ``slots``: initial slot of every agent (index = agent id);
    ``design``: the full gain set; ``period_s``: round period; ``margin``: minimum ``-dV``
    for a swap; ``range_m``: partners must be estimated closer than this (or be graph
    neighbours). Bids and proposals of other rounds than the current one are ignored.
    """

    agent_id: int
    slots: list[int]
    design: GainDesign
    period_s: float = 1.0
    margin: float = 0.002
    range_m: float = 4.0
    epoch: int = 0
    round: int = -1
    swaps: int = 0
    _bids: dict[int, SwapBid] = field(default_factory=dict)
    _proposals: dict[int, SwapPropose] = field(default_factory=dict)
    _claims: dict[int, tuple[int, int]] = field(default_factory=dict)
    _my_bid: SwapBid | None = None
    _my_proposal: SwapPropose | None = None
    _proposal_slots: tuple[int, int] = (-1, -1)  # (own, partner's) slot when proposing
    _round_t: float = -1e18
    _proposed: bool = False
    _claimed: bool = False

    def __post_init__(self) -> None:
        n = self.design.n
        if sorted(self.slots) != list(range(n)):
            raise ValueError(f"slots must be a permutation of 0..{n - 1}, got {self.slots}")
        if not 0 <= self.agent_id < n:
            raise ValueError(f"agent_id {self.agent_id} out of range")
        self.slots = list(self.slots)
        self._Ac, self._abar = slot_matrices(self.design)
        self._claims = {a: (s, 0) for a, s in enumerate(self.slots)}

    @property
    def slot(self) -> int:
        return self.slots[self.agent_id]

    def agent_in_slot(self, slot: int) -> int:
        return self.slots.index(slot)

    def neighbour_agents(self) -> tuple[int, ...]:
        """Agents currently flying the slots adjacent to this agent's slot."""
        return tuple(self.agent_in_slot(s) for s in self.design.neighbours(self.slot))

    # -- inbound
    def on_message(self, msg: SwapBid | SwapPropose | SlotClaim) -> None:
        """Record a message from another agent (own messages are ignored)."""
        if msg.sender == self.agent_id:
            return
        if not 0 <= msg.sender < self.design.n:
            return
        if isinstance(msg, SlotClaim):
            self._apply_claim(msg.sender, msg.slot, msg.epoch)
        elif isinstance(msg, SwapBid):
            self._bids[msg.sender] = msg
        elif isinstance(msg, SwapPropose):
            self._proposals[msg.sender] = msg

    def _apply_claim(self, agent: int, slot: int, epoch: int) -> None:
        if not 0 <= slot < self.design.n:
            return
        old_slot, old_epoch = self._claims.get(agent, (-1, -1))
        if epoch <= old_epoch:
            return
        self._claims[agent] = (slot, epoch)
        self.epoch = max(self.epoch, epoch)
        # The agent that held ``slot`` takes the claimant's old slot unless it has since
        # claimed something newer itself (a swap moves both).
        holder = self.slots.index(slot)
        if holder != agent:
            self.slots[holder] = self.slots[agent]
        self.slots[agent] = slot
        del old_slot

    # -- outbound
    def make_bid(self, t_s: float, u_formation: np.ndarray, rel: dict[int, np.ndarray]
                 ) -> SwapBid | None:
        """Start a round when a new one is due: ``u_formation`` ``(2,)`` this agent's
        unsaturated formation term, ``rel`` estimated positions ``{agent: (2,)}`` of agents
        it can see (own frame, metres). Returns the bid to publish, or None.

        ``t_s`` is a clock the team shares (the simulator clock, or synchronised wall-clock
        time): round ``r`` starts at ``r * period_s``, so agents that joined at different
        times still number their rounds alike."""
        r = int(math.floor(t_s / self.period_s))
        if r <= self.round:
            return None
        self.round = r
        self._round_t = r * self.period_s
        self._bids = {k: v for k, v in self._bids.items() if v.round >= r}
        self._proposals = {k: v for k, v in self._proposals.items() if v.round >= r}
        nbrs = set(self.neighbour_agents())
        entries = []
        u = np.asarray(u_formation, dtype=float)[:2]
        for j, p in sorted(rel.items()):
            p = np.asarray(p, dtype=float)[:2]
            if j == self.agent_id or not np.all(np.isfinite(p)):
                continue
            d2 = float(p @ p)
            if j in nbrs or d2 < self.range_m ** 2:
                entries.append((int(j), f32(-(u @ p)), f32(d2)))
        self._my_bid = SwapBid(sender=self.agent_id, round=self.round, epoch=self.epoch,
                               slot=self.slot, entries=tuple(entries))
        self._my_proposal = None
        self._proposed = self._claimed = False
        return self._my_bid

    def _dv(self, j: int) -> float | None:
        mine, theirs = self._my_bid, self._bids.get(j)
        if mine is None or theirs is None or theirs.round != mine.round:
            return None
        if theirs.slot != self.slots[j]:
            return None  # their view of their slot disagrees with ours: skip this round
        a = next((e for e in mine.entries if e[0] == j), None)
        b = next((e for e in theirs.entries if e[0] == self.agent_id), None)
        if a is None or b is None:
            return None
        si, sj = np.array(self.slot), np.array(self.slots[j])
        return float(pair_cost(np.array(a[1]), np.array(b[1]), np.array(a[2]), np.array(b[2]),
                               si, sj, self._Ac, self._abar))

    def make_proposal(self) -> SwapPropose | None:
        """After the round's bids arrived: the proposal to publish (partner -1 = none).

        An agent proposes to its lowest-``dV`` partner only if that partner would also pick
        it among the pairs this agent can evaluate (both see the same pair costs, so a
        mutual choice is the usual outcome)."""
        if self._my_bid is None or self._my_proposal is not None:
            return None
        best, best_dv = -1, -self.margin
        for j in sorted({e[0] for e in self._my_bid.entries}):
            dv = self._dv(j)
            if dv is not None and dv < best_dv:
                best, best_dv = j, dv
        self._my_proposal = SwapPropose(sender=self.agent_id, round=self.round,
                                        epoch=self.epoch, partner=best,
                                        dv=float(best_dv if best >= 0 else 0.0))
        self._proposal_slots = (self.slot, self.slots[best] if best >= 0 else -1)
        return self._my_proposal

    def make_claim(self) -> SlotClaim | None:
        """If this agent and its chosen partner proposed to each other this round: swap,
        and return this agent's new :class:`SlotClaim` to publish."""
        mine = self._my_proposal
        if mine is None or mine.partner < 0:
            return None
        theirs = self._proposals.get(mine.partner)
        if theirs is None or theirs.round != mine.round or theirs.partner != self.agent_id:
            return None
        j = mine.partner
        own0, theirs0 = self._proposal_slots
        if (self.slot, self.slots[j]) == (theirs0, own0):
            # The partner's claim of this very swap arrived first and was applied: the swap
            # is made. Swapping again would undo it (and the claim of that would undo it for
            # everyone): announce our side at the partner's epoch instead (for agents that
            # missed the partner's claim; a no-op for the others).
            epoch = self._claims[j][1]
            self._claims[self.agent_id] = (self.slot, epoch)
            self.swaps += 1
            self._my_proposal = None
            return SlotClaim(sender=self.agent_id, epoch=epoch, slot=self.slot)
        if (self.slot, self.slots[j]) != (own0, theirs0):
            return None  # another claim moved one of us since the proposals: not this round
        if self._beaten_by_interfering_pair(j, mine.dv):
            return None
        new_slot, their_new = self.slots[j], self.slot
        epoch = max(self.epoch, mine.epoch, theirs.epoch) + 1
        self.slots[j], self.slots[self.agent_id] = their_new, new_slot
        self._claims[self.agent_id] = (new_slot, epoch)
        self._claims[j] = (their_new, epoch)
        self.epoch = epoch
        self.swaps += 1
        self._my_proposal = None
        return SlotClaim(sender=self.agent_id, epoch=epoch, slot=new_slot)

    def step(self, t_s: float, u_formation: np.ndarray, rel: dict[int, np.ndarray],
             phase_s: float = 0.2) -> list[SwapBid | SwapPropose | SlotClaim]:
        """Drive one round by time: a bid when a round is due, the proposal ``phase_s``
        later, the claim (if any) ``2 * phase_s`` later. Call every control step after
        feeding received messages to :meth:`on_message`; publish what it returns (each on
        this agent's ``FleetKeys.coord(id)`` key, encoded with ``protocol.coord.encode``)."""
        if not 0 < 2 * phase_s < self.period_s:
            raise ValueError("need 0 < 2 * phase_s < period_s")
        bid = self.make_bid(t_s, u_formation, rel)
        if bid is not None:
            return [bid]
        out: list[SwapBid | SwapPropose | SlotClaim] = []
        since = t_s - self._round_t
        if self._my_bid is not None and self._my_proposal is None and not self._proposed \
                and since >= phase_s - 1e-9:
            prop = self.make_proposal()
            self._proposed = True
            if prop is not None:
                out.append(prop)
        elif self._proposed and not self._claimed and since >= 2 * phase_s - 1e-9:
            self._claimed = True
            claim = self.make_claim()
            if claim is not None:
                out.append(claim)
        return out

    def _beaten_by_interfering_pair(self, j: int, dv: float) -> bool:
        """Another mutual pair of this round, with a slot equal or adjacent to ours or our
        partner's, has a lower cost (ties: lower agent id): let it go first."""
        adj = self.design.adjacency
        ours = {self.slot, self.slots[j]}
        my_id = min(self.agent_id, j)
        for a, pa in self._proposals.items():
            b = pa.partner
            if a in (self.agent_id, j) or b < 0 or b in (self.agent_id, j) or a > b:
                continue
            pb = self._proposals.get(b)
            if pb is None or pb.round != self.round or pa.round != self.round or \
                    pb.partner != a:
                continue
            theirs = {self.slots[a], self.slots[b]}
            touching = any(x == y or adj[x, y] for x in ours for y in theirs)
            if touching and (pa.dv < dv or (pa.dv == dv and min(a, b) < my_id)):
                return True
        return False
