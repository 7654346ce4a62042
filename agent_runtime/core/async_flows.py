"""The asynchronous mode of one agent, pure: its cumulative flows, what it holds of its neighbours, its RK4 step.

The derivation and the proofs are in ``docs/async.md``.  In short: agent i owns, per neighbour j, the
cumulative mass ``P_ij`` it has sent to j, integrated at its own steps (its own h_i, its own clock) from
its z_i and its newest copy of z_j::

    dP_ij/dt = (a_ij / 2) (z_i - zhat_j)
    w_i z_i  = w_i z_i(0) - sum_j P_ij + sum_j Phat_ji          (Phat_ji: the newest P_ji received)

Every message carries (incarnation, sequence, z_i, {P_ij}); the receiver keeps the newest by
sequence, so a lost message is superseded by the next one and loss acts as extra delay.  Then
``sum_i w_i z_i + (mass sent, not yet taken in) = sum_i w_i z_i(0)`` at every instant, whatever is
lost, delayed or reordered, and once the latest values are delivered (the flush) the sum is exact.

z_i is *defined* by the formula: it is recomputed from the flows (``math.fsum``) after every step
and every take-in, never integrated on its own, so round-off cannot accumulate in the sum.

An ``AsyncAgent`` is driven from outside, by the in-process simulator (``async_network.py``), by the
replay (``async_replay.py``) or by an agent process: ``receive`` a message, ``step`` (take in the
newest held values, one RK4 step of h_i, publish), ``settle`` after the last step (take in only).
It records, for every step and settle, which (sender, incarnation, sequence) it used: those inputs
alone reproduce its trajectory bit for bit.  ``naive=True`` is the baseline without flows: the last
received z_j used directly, the whole gain a_ij, no bookkeeping; its sum drifts.
"""
from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from agent_runtime.core.control_law import LocalDynamics
from agent_runtime.core.rk4 import N_STAGES, combine, stage_point

Value = tuple[float, ...]  # one number per output channel (m of them)
Used = tuple[tuple[int, int, int], ...]  # (sender, incarnation, sequence) of every held message, by sender


@dataclass(frozen=True, slots=True)
class FlowMessage:
    """What agent ``sender`` publishes after each of its steps (and retransmits in the flush).

    ``seq`` k is its state after k steps (seq 0: the initial state; a scheduled joiner's first is the
    step it enters at), ``t`` its local time k h.
    ``flows`` holds (j, incarnation of j's life the edge is with, P_sender,j) for every neighbour
    j it has an edge with; a neighbour it names not, or names with another incarnation, reads 0.
    ``final``: the sender has taken its last step; its flows will not change again.
    """

    sender: int
    incarnation: int
    seq: int
    t: float
    z: Value
    flows: tuple[tuple[int, int, Value], ...]
    final: bool = False

    def flow_to(self, receiver: int, receiver_incarnation: int, m: int) -> Value:
        """P_sender,receiver as this message states it for that life of the receiver (zeros if none)."""
        for j, inc, p in self.flows:
            if j == receiver:
                return p if inc == receiver_incarnation else (0.0,) * m
        return (0.0,) * m

    def same_value(self, other: "FlowMessage") -> bool:
        return (self.t, self.z, self.flows, self.final) == (other.t, other.z, other.flows, other.final)

    def problems(self, m: int) -> list[str]:
        """What is wrong with the message's fields for m output channels (empty: nothing).

        For the decoder at the wire boundary: ``AsyncAgent.receive`` trusts a message it is given.
        """
        out = []
        if self.seq < 0 or self.incarnation < 0:
            out.append(f"sequence {self.seq} and incarnation {self.incarnation} must be >= 0")
        values = [("z", self.z)] + [(f"flow to {j}", p) for j, _, p in self.flows]
        for what, v in values:
            if len(v) != m:
                out.append(f"{what}: expected {m} number(s), found {len(v)}")
            elif not all(math.isfinite(x) for x in v):
                out.append(f"{what}: expected finite numbers, found {list(v)}")
        if not math.isfinite(self.t):
            out.append(f"t: expected a finite number, found {self.t}")
        if len({j for j, _, _ in self.flows}) != len(self.flows):
            out.append("flows: a neighbour named twice")
        return out


@dataclass(frozen=True, slots=True)
class Ack:
    """``sender`` holds ``to``'s message ``seq`` of life ``to_incarnation`` (sent for every final it receives)."""

    sender: int
    to: int
    to_incarnation: int
    seq: int


class Receipt(enum.Enum):
    """What ``AsyncAgent.receive`` did with a message (callers count and act by these, never by text)."""

    NEW = "new"  # the newest from its sender: held until the next take-in
    DUPLICATE = "duplicate"  # the same sequence and value again (a retransmission): nothing to do
    SUPERSEDED = "superseded"  # a sequence that goes back (reordered, late): ignored
    CONFLICT = "conflict"  # the same sequence with another value, or a value after the sender's final
    OLD_LIFE = "old life"  # from an incarnation older than the one held, or from a life dropped: ignored
    FOREIGN = "foreign"  # not from a neighbour: ignored


@dataclass(frozen=True)
class AsyncSetup:
    """One agent as the asynchronous mode steps it: fixed for the whole run."""

    id: int
    dynamics: LocalDynamics
    weight: float
    h: float
    n_steps: int
    neighbours: tuple[tuple[int, float], ...]  # (j, a_ij) in increasing j; undirected: a_ij = a_ji
    incarnation: int = 0
    naive: bool = False
    first: int = 0  # a scheduled joiner: the step of its own clock it enters at (its first message's sequence)

    def gain(self, j: int) -> float:
        for k, a in self.neighbours:
            if k == j:
                return a
        raise KeyError(j)


@dataclass
class AsyncRecord:
    """What an agent used: per step and per settle, the (sender, incarnation, sequence) of every held message."""

    agent: int
    steps: list[Used] = field(default_factory=list)
    settles: list[Used] = field(default_factory=list)

    def to_dict(self) -> dict:
        return {"agent": self.agent, "steps": [[list(u) for u in used] for used in self.steps],
                "settles": [[list(u) for u in used] for used in self.settles]}

    @classmethod
    def from_dict(cls, d: Mapping) -> "AsyncRecord":
        def used(x) -> Used:
            return tuple((int(j), int(inc), int(seq)) for j, inc, seq in x)
        return cls(agent=int(d["agent"]), steps=[used(x) for x in d["steps"]],
                   settles=[used(x) for x in d["settles"]])


@dataclass(frozen=True)
class StepMap:
    """One RK4 step of h of the agent's closed loop with the neighbour values held, as the affine map it is.

    Over a step the held values are constant, so ``ds/dt = M s + N v`` with
    ``v = (u - b z) / w`` (``u = sum_j g_j zhat_j``, ``b = sum_j g_j``, g_j the edge gains) is linear
    in (s, u), and so is its RK4 step: ``s' = Phi s + Gamma u``.  The map is built by running the RK4
    stages (``rk4.stage_point``, ``LocalDynamics.rhs``, ``rk4.combine``) on the unit vectors, so it is
    RK4 itself, equal to the stage-by-stage evaluation up to round-off; every user of the mode (the
    simulator, the replay, an agent process) applies the same map, which is what makes the replay bit
    for bit.  ``zsum = Zs s + Zu u`` is sum_r c_r z^(r) over the stages (c = 1, 2, 2, 1): the edge
    flows' RK4 combination needs it.
    """

    phi: np.ndarray
    gamma: np.ndarray
    zs: np.ndarray
    zu: np.ndarray

    @classmethod
    def build(cls, d: LocalDynamics, weight: float, h: float, b: float) -> "StepMap":
        size, m = d.size, d.m

        def rk4(s: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            slopes: list[np.ndarray] = []
            zsum = np.zeros(m)
            for stage in range(N_STAGES):
                point = stage_point(s, slopes[-1] if stage else None, stage, h)
                z = d.abstraction(point)
                zsum = zsum + (1.0 if stage in (0, 3) else 2.0) * z
                slopes.append(d.rhs(point, (u - b * z) / weight))
            return combine(s, slopes, h), zsum

        phi, zs = np.zeros((size, size)), np.zeros((m, size))
        gamma, zu = np.zeros((size, m)), np.zeros((m, m))
        for k in range(size):
            phi[:, k], zs[:, k] = rk4(np.eye(size)[k], np.zeros(m))
        for c in range(m):
            gamma[:, c], zu[:, c] = rk4(np.zeros(size), np.eye(m)[c])
        for a in (phi, gamma, zs, zu):
            a.flags.writeable = False
        return cls(phi=phi, gamma=gamma, zs=zs, zu=zu)

    def __post_init__(self) -> None:
        # one output channel: u and sum_r c_r z^(r) are numbers (the same products, no arrays made per step)
        object.__setattr__(self, "_one", (self.gamma[:, 0].copy(), self.zs[0].copy(), float(self.zu[0, 0]))
                           if self.gamma.shape[1] == 1 else None)

    def apply(self, s: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the state after the step, sum_r c_r z^(r))."""
        return self.phi @ s + self.gamma @ u, self.zs @ s + self.zu @ u

    def apply1(self, s: np.ndarray, u: float) -> tuple[np.ndarray, float]:
        """``apply`` for one output channel, u and the stage sum as numbers."""
        g, zs, zu = self._one
        return self.phi @ s + g * u, float(zs @ s) + zu * u


class ConflictError(RuntimeError):
    """Two messages of one sender with the same sequence and different values (names the sender)."""

    def __init__(self, sender: int, seq: int, text: str) -> None:
        super().__init__(text)
        self.sender = sender
        self.seq = seq


def mass_of(wz0: Value, own: Sequence[Value], heard: Sequence[Value]) -> Value:
    """w_i z_i = w_i z_i(0) - sum_j P_ij + sum_j Phat_ji per channel, correctly rounded (``math.fsum``)."""
    return tuple(math.fsum([wz0[c], *(-p[c] for p in own), *(q[c] for q in heard)]) for c in range(len(wz0)))


class AsyncAgent:
    """One agent's asynchronous bookkeeping and stepping (no I/O, no clock: it is driven from outside)."""

    def __init__(self, setup: AsyncSetup, s0: np.ndarray) -> None:
        d = setup.dynamics
        self.setup = setup
        self.m = d.m
        self._zs = d.z_slice
        self._gains = dict(setup.neighbours)  # a_ij
        self.s = np.array(s0, dtype=float)
        self.k = setup.first
        z0 = tuple(float(x) for x in d.abstraction(self.s))
        # the entry mass w_i z_i(0), one product per channel: the sum's starting point, the checks' too
        self.wz0: Value = tuple(setup.weight * x for x in z0)
        self.flows: dict[int, tuple[int, Value]] = {}  # j -> (incarnation of j's life, P_ij)
        self.held: dict[int, FlowMessage] = {}  # taken in: the values used at the last step or settle
        self.inbox: dict[int, FlowMessage] = {}  # the newest received from each sender (>= held)
        self.gone: dict[int, int] = {}  # a dropped neighbour's last incarnation: its messages are ignored
        self.acked: dict[int, int] = {}  # the highest sequence of ours each neighbour acknowledged
        self._heard: dict[int, Value] = {}  # Phat_ji: what each held message says j sent us
        self._used: Used = ()  # (sender, incarnation, sequence) of the held messages, by sender
        # each end owns half the edge (the sum of both ends is ctr:abs); the naive baseline takes all of a_ij
        self._gain = {j: a if setup.naive else 0.5 * a for j, a in setup.neighbours}
        self._maps: dict[tuple[int, ...], StepMap] = {}  # live edges -> the step map of their gain sum
        self._prepare()
        self.record = AsyncRecord(setup.id)
        self.published: list[FlowMessage] = [self._message()]

    # --- what the agent says ----------------------------------------------
    @property
    def stopped(self) -> bool:
        return self.k >= self.setup.n_steps

    @property
    def z(self) -> Value:
        if self.m == 1:
            return (float(self.s[-1]),)
        return tuple(float(x) for x in self.s[self._zs])

    @property
    def message(self) -> FlowMessage:
        """The latest published message (seq ``k``): what a retransmission sends again."""
        return self.published[-1]

    def _message(self) -> FlowMessage:
        flows = () if self.setup.naive else tuple((j, inc, p) for j, (inc, p) in sorted(self.flows.items()))
        return FlowMessage(sender=self.setup.id, incarnation=self.setup.incarnation, seq=self.k,
                           t=self.k * self.setup.h, z=self.z, flows=flows, final=self.stopped)

    def mass(self) -> Value:
        """w_i z_i from the flows and the held values (what z_i is set to)."""
        if self.m == 1:  # the same sum as mass_of, without its per-channel loop
            return (math.fsum([self.wz0[0], *[-p[0] for _, p in self.flows.values()],
                               *[q[0] for q in self._heard.values()]]),)
        return mass_of(self.wz0, [p for _, p in self.flows.values()], list(self._heard.values()))

    def _set_z(self) -> None:
        if self.setup.naive:
            return
        w = self.setup.weight
        mass = self.mass()
        if self.m == 1:
            self.s[-1] = mass[0] / w if w != 1.0 else mass[0]
        else:
            self.s[self._zs] = [x / w if w != 1.0 else x for x in mass]

    # --- what the agent hears ---------------------------------------------
    def receive(self, msg: FlowMessage) -> Receipt:
        """File ``msg`` in the inbox if it is the newest of its sender; say what was done with it."""
        j = msg.sender
        if j not in self._gains:
            return Receipt.FOREIGN
        if j in self.gone and msg.incarnation <= self.gone[j]:
            return Receipt.OLD_LIFE
        cur = self.inbox.get(j)
        if cur is None or msg.incarnation > cur.incarnation:
            self.inbox[j] = msg
            return Receipt.NEW
        if msg.incarnation < cur.incarnation:
            return Receipt.OLD_LIFE
        if msg.seq < cur.seq:
            return Receipt.SUPERSEDED
        if msg.seq == cur.seq:
            return Receipt.DUPLICATE if msg.same_value(cur) else Receipt.CONFLICT
        if cur.final:  # nothing may follow a final message of the same life
            return Receipt.CONFLICT
        self.inbox[j] = msg
        return Receipt.NEW

    def conflict_text(self, msg: FlowMessage) -> str:
        """The one-line reason for a ``Receipt.CONFLICT``, naming the sender."""
        cur = self.inbox[msg.sender]
        if msg.seq == cur.seq:
            return (f"agent {self.setup.id}: agent {msg.sender} sent two different values with sequence "
                    f"{msg.seq} (incarnation {msg.incarnation}): z = {list(cur.z)} and z = {list(msg.z)}")
        return (f"agent {self.setup.id}: agent {msg.sender} sent sequence {msg.seq} after its final message "
                f"{cur.seq} (incarnation {msg.incarnation})")

    def receive_ack(self, ack: Ack) -> bool:
        """Note that ``ack.sender`` holds our message ``ack.seq``; False if the ack is not for this life."""
        if ack.to != self.setup.id or ack.to_incarnation != self.setup.incarnation or ack.sender not in self._gains:
            return False
        self.acked[ack.sender] = max(self.acked.get(ack.sender, -1), ack.seq)
        return True

    def ack_of(self, msg: FlowMessage) -> Ack:
        return Ack(sender=self.setup.id, to=msg.sender, to_incarnation=msg.incarnation,
                   seq=self.inbox[msg.sender].seq if msg.sender in self.inbox else msg.seq)

    def drop(self, j: int) -> None:
        """A departed neighbour: its edge's terms leave z_i (both P_ij and Phat_ji), exact by construction."""
        last = self.inbox.get(j, self.held.get(j))
        if last is not None:
            self.gone[j] = max(self.gone.get(j, -1), last.incarnation)
        self.inbox.pop(j, None)
        self.held.pop(j, None)
        self._heard.pop(j, None)
        self.flows.pop(j, None)
        self.acked.pop(j, None)
        self._used = tuple(u for u in self._used if u[0] != j)
        self._prepare()
        self._set_z()

    def consensus_input(self) -> np.ndarray:
        """v_i = (u_i - b_i z_i) / w_i with the values held now: what the lower level is fed (for telemetry)."""
        _, edges, u = self._inputs
        b = math.fsum(g for _, g, _ in edges)
        return (np.asarray(u, dtype=float).reshape(self.m) - b * np.asarray(self.z)) / self.setup.weight

    def has_news(self) -> bool:
        """Is something in the inbox that is not held yet (a take-in would change the values used)?"""
        return any(self.held.get(j) is not msg for j, msg in self.inbox.items())

    # --- what the agent does ----------------------------------------------
    def _take_in(self) -> Used:
        """The inbox becomes the held values: a new life restarts its edge at zero flow; z_i follows."""
        changed = False
        me, inc, naive = self.setup.id, self.setup.incarnation, self.setup.naive
        for j, msg in self.inbox.items():
            old = self.held.get(j)
            if old is msg:
                continue
            changed = True
            if not naive and (old is None or old.incarnation != msg.incarnation):
                self.flows[j] = (msg.incarnation, (0.0,) * self.m)  # an edge starts with zero flows
            self.held[j] = msg
            if not naive:
                self._heard[j] = msg.flow_to(me, inc, self.m)
        if changed:  # unchanged values give the very same z: the formula of the same numbers
            self._set_z()
            self._used = tuple((j, msg.incarnation, msg.seq) for j, msg in sorted(self.held.items()))
            self._prepare()
        return self._used

    def _prepare(self) -> None:
        """What the next steps use, fixed until the held values change: live edges, their gains and values, u."""
        held, setup = self.held, self.setup
        # a neighbour that took its last step has a frozen P_ji: the edge carries no more flow either way
        live = tuple(j for j, _, _ in self._used if not held[j].final)
        step = self._maps.get(live)
        if step is None:
            step = self._maps[live] = StepMap.build(setup.dynamics, setup.weight, setup.h,
                                                    math.fsum(self._gain[j] for j in live))
        gains = [self._gain[j] for j in live]
        if self.m == 1:
            zhat = [held[j].z[0] for j in live]
            u = math.fsum([g * z for g, z in zip(gains, zhat)])
        else:
            zhat = [np.array(held[j].z) for j in live]
            u = sum((g * z for g, z in zip(gains, zhat)), np.zeros(self.m))
        self._inputs = (step, tuple(zip(live, gains, zhat)), u)

    def step(self) -> FlowMessage:
        """Take in, one RK4 step of h_i with the held values, publish: the message of sequence k + 1."""
        if self.stopped:
            raise RuntimeError(f"agent {self.setup.id}: step {self.k} is past its last step {self.setup.n_steps}")
        self.record.steps.append(self._take_in())
        step, edges, u = self._inputs
        if self.m == 1:
            self.s, zsum = step.apply1(self.s, u)
        else:
            self.s, zsum = step.apply(self.s, u)
        if not self.setup.naive:
            flows, c = self.flows, self.setup.h / 6.0
            for j, g, zj in edges:
                inc, p = flows[j]
                # dP_ij = h/6 sum_r c_r g_ij (z_i^(r) - zhat_j): the RK4 combination of the edge's rate
                if self.m == 1:
                    flows[j] = (inc, (p[0] + c * (g * (zsum - 6.0 * zj)),))
                else:
                    flows[j] = (inc, tuple(float(x) for x in np.asarray(p) + c * (g * (zsum - 6.0 * zj))))
        self.k += 1
        self._set_z()
        msg = self._message()
        self.published.append(msg)
        return msg

    def settle(self) -> Used:
        """After the last step: take in the newest held values (the flush), no step; z_i follows."""
        if not self.stopped:
            raise RuntimeError(f"agent {self.setup.id}: settle before its last step ({self.k} of "
                               f"{self.setup.n_steps})")
        used = self._take_in()
        self.record.settles.append(used)
        return used

    # --- the end ----------------------------------------------------------
    def flushed(self) -> bool:
        """Every neighbour not dropped acknowledged our final and we hold its final (naive: nothing to flush)."""
        if not self.stopped:
            return False
        if self.setup.naive:
            return True
        for j in self._gains:
            if j in self.gone and j not in self.held:
                continue
            msg = self.held.get(j)
            if msg is None or not msg.final or self.acked.get(j, -1) < self.k:
                return False
        return True

    def unflushed(self) -> dict[int, float]:
        """Per neighbour, the size (largest channel) of our flow it has not acknowledged: P_ij(final) - P_ij(acked)."""
        out = {}
        for j, (inc, p) in self.flows.items():
            seq = self.acked.get(j, -1)
            seen = (self.published[seq - self.setup.first].flow_to(j, inc, self.m) if seq >= self.setup.first
                    else (0.0,) * self.m)
            size = max(abs(a - b) for a, b in zip(p, seen))
            if seq < self.k and size > 0.0:
                out[j] = size
        return out
