"""Who hears whom: the *heard* mask of a STATE message, and the watchdog for a deaf neighbour stream.

Every agent's STATE carries a bit mask of the linked agents it heard lately (:func:`heard_mask`): bit
``b`` says that the sender heard ``links(sender)[b]`` — its ``b``-th linked agent, in the order
:meth:`~rotorswarm.swarm.config.SwarmConfig.links` gives — within ``neighbour_timeout`` of world time.
(At most :data:`HEARD_BITS` links are reported; a sender's farther links never set a bit.)

Why. Over ``udp/`` links a pair of agents can be connected and still deaf one way: a declaration sent
on the ``udp/`` link before the pair's ``tcp/`` one came up is lost for good with its datagram, or an
acceptor keeps a ``udp/`` link its opener gave up on (docs/reliability.md, "Across hosts"). The deaf
agent then takes its neighbour for gone and heals its ring around it, while the neighbour flies on in
everyone else's ring: the agents' graphs disagree, and the formation settles rotating and unbalanced
(one CI run, 54 %). The agent itself cannot tell a deaf stream from a lost neighbour; the others can.

:class:`DeafWatch` is that test: agent ``i`` is *deaf* to an agent ``j`` it subscribes to while ``j``
has sent it nothing fresh and another agent ``k`` that it does hear reports hearing ``j``. After
``after_s`` of deafness (wall time: this watches the network, not the flight) the agent dials again
(:meth:`~rotorswarm.swarm.agent.Agent._reconnect`). An agent that nobody hears — lost, stalled or cut
off — is never a reason to dial. Pure: no network, no clock of its own.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence

from rotorswarm.swarm.messages import Message, heard_of

HEARD_BITS = 52  # a float64 holds every integer below 2**53: a mask of 52 bits is exact, with margin


def fresh(msg: Message | None, t: float, timeout: float) -> bool:
    """Whether ``msg`` (a STATE) is within ``timeout`` of world time ``t``."""
    return msg is not None and t - msg.stamp <= timeout


def heard_mask(links: Sequence[int], states: Mapping[int, Message], t: float, timeout: float) -> int:
    """The mask of the agents among ``links`` (in that order) whose newest state in ``states`` is fresh
    at world time ``t``."""
    mask = 0
    for b, j in enumerate(links[:HEARD_BITS]):
        if fresh(states.get(j), t, timeout):
            mask |= 1 << b
    return mask


def hears(msg: Message, j: int, links_of_sender: Sequence[int]) -> bool:
    """Whether the STATE ``msg`` says its sender hears agent ``j`` (``links_of_sender``: the sender's
    links, in order)."""
    try:
        b = list(links_of_sender[:HEARD_BITS]).index(j)
    except ValueError:
        return False
    return bool(heard_of(msg.body) >> b & 1)


class DeafWatch:
    """Agent ``i``'s watch over the streams of the agents it subscribes to.

    Parameters
    ----------
    links_of
        Each agent's links, in order (``links_of[k]``: agent ``k``'s; the swarm's configuration gives
        them all).
    timeout
        World time after which a state is stale (the configuration's ``neighbour_timeout``, s).
    after_s
        How long (wall time, s) a stream may be deaf, with another agent hearing its sender, before
        :meth:`check` names it.
    """

    def __init__(self, links_of: Mapping[int, Sequence[int]], timeout: float, after_s: float) -> None:
        self.links_of, self.timeout, self.after_s = links_of, timeout, after_s
        self.since: dict[int, float] = {}  # agent → when (wall time) the deafness to it was first seen

    def deaf(self, subscribed: Collection[int], states: Mapping[int, Message], t: float) -> dict[int, int]:
        """The agents among ``subscribed`` that ``states`` (sender → newest STATE) has nothing fresh of
        at world time ``t`` while another, fresh sender reports hearing them: {deaf-to agent: witness}."""
        out = {}
        for j in subscribed:
            if fresh(states.get(j), t, self.timeout):
                continue
            for k, msg in states.items():
                if k != j and fresh(msg, t, self.timeout) and hears(msg, j, self.links_of.get(k, ())):
                    out[j] = k
                    break
        return out

    def check(
        self, now: float, subscribed: Collection[int], states: Mapping[int, Message], t: float
    ) -> tuple[int, int, float] | None:
        """At wall time ``now`` (world time ``t``): ``(j, k, seconds)`` for an agent ``j`` this agent has
        been deaf to for at least ``after_s`` while ``k`` hears it, else None."""
        deaf = self.deaf(subscribed, states, t)
        self.since = {j: self.since.get(j, now) for j in deaf}
        for j, k in sorted(deaf.items()):
            if now - self.since[j] >= self.after_s:
                return j, k, now - self.since[j]
        return None

    def reset(self) -> None:
        """Forget what was seen (after a new session: every stream starts again)."""
        self.since.clear()
