"""Ring management on board: who an agent's cycle-graph neighbours are while agents come and go.

Pure functions and a small record keeper, with no network: the onboard node (:mod:`.node`) feeds them
the newest STATE message of each linked agent, and the agent process (:mod:`.agent`) turns their answers
into subscriptions and status events.

Healing (erratum 14): agent ids are numbered along the shape when the swarm starts, so the cycle graph
of (5.4) is the ring of ids. An agent's previous (next) neighbour is the first *live* agent before
(after) it within ``reach`` places; an agent is live while its newest state says it flies (FLYING or
HOLDING) and is younger than ``neighbour_timeout`` in world time. A lost agent is thereby skipped within
that time, and a restarted one is taken back as soon as its states arrive again. An agent listens
outwards on each side only up to the first live agent (:func:`wanted`): normally its two ring
neighbours, and a second neighbour only while the first one is gone.

Order repair (beyond the thesis; :func:`~rotorswarm.formation.balancing.repair_ring` in one process): a
swarm of up to :data:`FULL_LINKS_MAX` agents on a closed curve links every pair, and each agent listens to
every linked agent and takes as its neighbours the live agents nearest behind and ahead of it *along the
curve* (:func:`arc_neighbours`), keeping its current ones while they are still nearest within a tolerance
(agents on one spot keep their roles). A ring in the agents' order is thereby never changed; any other —
a scrambled start, a shape switch that reorders the agents, a ring that winds round the curve twice — is
replaced by the agents' order along the curve at the next law tick, in every agent from the positions it
hears. Larger swarms keep the ring of ids (links within ``reach`` only).
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Mapping
from typing import Any

from rotorswarm.swarm.messages import Message, Mode, mode_of

FLYING_MODES = (Mode.FLYING, Mode.HOLDING)
FULL_LINKS_MAX = 32  # a closed-curve swarm of up to this many agents links every pair (order repair)
ARC_TIE = 1e-3  # relative to the curve's length: nearer than this counts as equally near (keep neighbours)


def state_mode(msg: Message) -> Mode | None:
    """The mode a STATE message reports, or None if its value is not a known :class:`Mode`."""
    return mode_of(msg.body)


def live_states(
    states: Mapping[int, Message], t: float, timeout: float, order: Iterable[int] | None = None
) -> dict[int, Message]:
    """The live agents among ``states`` (id → newest STATE) at world time ``t``: flying, and heard from
    within ``timeout``. The result follows ``order`` (default: that of ``states``); a state with an
    unknown mode value makes its sender not live."""
    out = {}
    for j in states if order is None else order:
        msg = states.get(j)
        if msg is not None and state_mode(msg) in FLYING_MODES and t - msg.stamp <= timeout:
            out[j] = msg
    return out


def ring_neighbours(i: int, n: int, reach: int, live: Collection[int]) -> tuple[int, int] | None:
    """(previous, next) live agents of agent ``i`` around the ring of ids ``0..n−1``, looking at most
    ``reach`` places each way; None if one side has no live agent in reach (the agent then holds)."""
    prev = next((j for k in range(1, reach + 1) if (j := (i - k) % n) in live), None)
    nxt = next((j for k in range(1, reach + 1) if (j := (i + k) % n) in live), None)
    if prev is None or nxt is None:
        return None
    return prev, nxt


def arc_neighbours(
    i: int, s: Mapping[int, float], length: float, current: tuple[int, int] | None, tie: float = ARC_TIE
) -> tuple[int, int] | None:
    """(previous, next) of agent ``i`` by the arc positions ``s`` (id → arc length along a closed curve of
    length ``length``; ``i`` and every live agent heard): the agents nearest behind and ahead along the
    curve, the ``current`` ones kept while within ``tie`` × length of the nearest (ties broken by id). None
    with fewer than two other agents."""
    others = [j for j in s if j != i]
    if len(others) < 2:
        return None
    eps = tie * length
    fwd = {j: (s[j] - s[i]) % length for j in others}  # how far ahead along the curve, in [0, length)
    back = {j: (s[i] - s[j]) % length for j in others}  # how far behind

    def near(d: float) -> float:  # an agent on our own spot counts as at distance ~0, on either side
        return d - length if d > length - eps else d

    def between(dist: dict[int, float], nb: int, skip: int) -> bool:  # someone clearly nearer than nb?
        return any(eps < dist[j] < near(dist[nb]) - eps for j in others if j not in (nb, skip))

    if current is not None:
        cp, cn = current
        if cp != cn and cp in fwd and cn in fwd and not between(fwd, cn, cp) and not between(back, cp, cn):
            return cp, cn
    nxt = min(others, key=lambda j: (fwd[j], j))
    prv = min((j for j in others if j != nxt), key=lambda j: (back[j], j))
    return prv, nxt


def wanted(i: int, n: int, reach: int, live: Collection[int]) -> set[int]:
    """The agents whose states agent ``i`` needs: on each side of the ring, those up to and including
    the first live one (within ``reach``)."""
    want = set()
    for side in (-1, 1):
        for k in range(1, reach + 1):
            j = (i + side * k) % n
            want.add(j)
            if j in live:
                break
    return want


class RingRecord:
    """The ring an agent flies on and the record of its changes (who was lost, who joined, and when)."""

    def __init__(self) -> None:
        self.current: tuple[int, int] | None = None
        self.changes: list[dict[str, Any]] = []

    def update(self, t: float, nb: tuple[int, int] | None, last_heard: Mapping[int, float]) -> list[dict[str, Any]]:
        """Take the neighbours ``nb`` found at ``t`` (None: a side is missing, the ring is kept as it was).

        Returns the new change records: ``{"t", "lost", "last_heard", "detected_after_s", "ring"}`` for each
        agent that left the ring (``last_heard``: the stamp of its newest state, NaN if never heard) and
        ``{"t", "joined", "ring"}`` for each that came in. The first ring found is not a change.
        """
        if nb is None or nb == self.current:
            return []
        new: list[dict[str, Any]] = []
        if self.current is not None:
            for j in sorted(set(self.current) - set(nb)):
                heard = last_heard.get(j, float("nan"))
                new.append({"t": t, "lost": j, "last_heard": heard, "detected_after_s": t - heard, "ring": nb})
            for j in sorted(set(nb) - set(self.current)):
                new.append({"t": t, "joined": j, "ring": nb})
        self.current = nb
        self.changes.extend(new)
        return new
