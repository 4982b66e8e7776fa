"""Who hears whom (swarm/hearing.py): the heard mask of a STATE, and the watch that finds a deaf stream.

The fault it answers (docs/reliability.md, "Across hosts"): a pair of agents connected and still deaf one
way — a declaration lost on a ``udp/`` link, or a ``udp/`` link one side gave up — made one agent heal
its ring around a neighbour that everyone else still flew with; the formation settled rotating and 54 %
unbalanced in one CI run. The deaf agent cannot tell that from a lost neighbour; the others can.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest

from rotorswarm.swarm.hearing import HEARD_BITS, DeafWatch, heard_mask, hears
from rotorswarm.swarm.messages import Kind, Message, Mode, decode, encode, heard_of, state_body

TIMEOUT = 0.3


def _state(sender: int, stamp: float, heard: int = 0) -> Message:
    body = state_body(np.zeros(3), np.zeros(3), Mode.FLYING, heard)
    return decode(encode(Kind.STATE, sender, 1, stamp, time.time(), 7, body))


LINKS = {0: [1, 2, 3], 1: [0, 2, 3], 2: [0, 1, 3], 3: [0, 1, 2]}  # four agents, every pair linked


def _mask(sender: int, *heard: int) -> int:
    return sum(1 << LINKS[sender].index(j) for j in heard)


def test_the_heard_mask_names_the_fresh_states_among_the_links_in_order():
    states = {1: _state(1, 10.0), 3: _state(3, 9.6), 2: _state(2, 9.8)}
    # at t = 10: 1 and 2 are fresh (within 0.3 s), 3 is 0.4 s old
    assert heard_mask([1, 2, 3], states, 10.0, TIMEOUT) == 0b011
    assert heard_mask([3, 2, 1], states, 10.0, TIMEOUT) == 0b110  # the bits follow the links' order
    assert heard_mask([1, 2, 3], {}, 10.0, TIMEOUT) == 0
    many = list(range(1, 60))  # beyond HEARD_BITS links, the farther ones set no bit
    full = {j: _state(j, 10.0) for j in many}
    assert heard_mask(many, full, 10.0, TIMEOUT) == (1 << HEARD_BITS) - 1


def test_a_state_carries_its_heard_mask_through_the_wire_exactly():
    for mask in (0, 1, 0b1011, (1 << HEARD_BITS) - 1):
        assert heard_of(_state(1, 0.0, mask).body) == mask
    msg = _state(0, 5.0, _mask(0, 2, 3))
    assert hears(msg, 2, LINKS[0]) and hears(msg, 3, LINKS[0]) and not hears(msg, 1, LINKS[0])
    assert not hears(msg, 9, LINKS[0])  # not a link of the sender: never "heard"


def test_the_watch_names_a_stream_deaf_once_another_agent_has_heard_its_sender_for_long_enough():
    # Agent 2 subscribes to 1 and 3, and hears only 3; agent 3 reports hearing 1 (and 2).
    watch = DeafWatch(LINKS, TIMEOUT, after_s=3.0)
    states = {3: _state(3, 20.0, _mask(3, 1, 2))}
    assert watch.deaf({1, 3}, states, 20.0) == {1: 3}
    assert watch.check(100.0, {1, 3}, states, 20.0) is None  # deaf since now
    assert watch.check(102.9, {1, 3}, states, 20.1) is None
    j, k, s = watch.check(103.0, {1, 3}, states, 20.1)
    assert (j, k) == (1, 3) and s == pytest.approx(3.0)
    # a stream we do not subscribe to is nobody's business
    assert DeafWatch(LINKS, TIMEOUT, 3.0).deaf({3}, states, 20.0) == {}


def test_an_agent_nobody_hears_is_lost_not_a_deaf_stream():
    watch = DeafWatch(LINKS, TIMEOUT, after_s=3.0)
    states = {3: _state(3, 20.0, _mask(3, 2)), 1: _state(1, 12.0, _mask(1, 2, 3))}  # 1 silent since t = 12
    for k in range(50):
        assert watch.check(100.0 + k, {1, 3}, states, 20.0) is None
    # A witness whose own state is stale is no witness: 1's old report about 0 does not count.
    assert watch.deaf({0, 3}, {3: _state(3, 20.0, 0), 1: _state(1, 12.0, _mask(1, 0))}, 20.0) == {}


def test_hearing_again_or_losing_the_witness_starts_the_count_again():
    watch = DeafWatch(LINKS, TIMEOUT, after_s=3.0)
    deaf = {3: _state(3, 20.0, _mask(3, 1))}
    assert watch.check(100.0, {1, 3}, deaf, 20.0) is None
    both = {**deaf, 1: _state(1, 21.9)}
    assert watch.check(102.0, {1, 3}, both, 22.0) is None  # heard 1 again
    assert watch.check(103.5, {1, 3}, {3: _state(3, 23.4, _mask(3, 1))}, 23.5) is None  # deaf again since 103.5
    assert watch.check(106.4, {1, 3}, {3: _state(3, 26.3, _mask(3, 1))}, 26.4) is None
    assert watch.check(106.6, {1, 3}, {3: _state(3, 26.5, _mask(3, 1))}, 26.6)[:2] == (1, 3)
    watch.reset()
    assert watch.check(107.0, {1, 3}, {3: _state(3, 27.0, _mask(3, 1))}, 27.0) is None


@pytest.mark.serial  # real Zenoh sessions, timed
def test_an_agent_deaf_to_a_neighbour_that_others_hear_dials_again_and_hears_it():
    """Three agents on loopback (transport = "tcp+udp", real Zenoh sessions): agent 1's subscription to
    agent 0 is undeclared behind its back, as a declaration lost on a ``udp/`` link would leave it. Agent 2
    still hears 0 and says so in its states; within DEAF_PEER_S (and a margin) agent 1 dials again, with
    that reason, and hears agent 0 again."""
    from rotorswarm.formation.case import grid_start
    from rotorswarm.swarm.agent import DEAF_PEER_S, Agent
    from rotorswarm.swarm.config import SwarmConfig
    from rotorswarm.swarm.launch import free_base_port

    shape = {"type": "circle", "center": [0, 0], "radius": 1.0}
    cfg = SwarmConfig(
        n=3, shape=shape, start=grid_start(3, 1.0).tolist(), base_port=free_base_port(3), transport="tcp+udp"
    )
    agents = [Agent(cfg, i, logging.getLogger(f"test-agent-{i}")) for i in range(3)]
    try:
        for a in agents:
            a.world_nonce = 1  # the world has started
            a.failsafe.mode = Mode.FLYING

        def fly(seconds: float, t: float) -> float:
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                t += 0.02
                for a in agents:
                    a.last_t = t
                    a._send_state(t, np.zeros(3), np.zeros(3))
                    a._sample_at = time.monotonic()  # its samples come (no world here)
                agents[1]._check_link(time.monotonic())
                time.sleep(0.02)
            return t

        def heard(i: int, j: int, t: float) -> bool:
            got = agents[i].peers.get(j)
            return got is not None and t - got[0].stamp <= cfg.neighbour_timeout

        t = fly(2.0, 0.0)
        assert all(heard(i, j, t) for i in range(3) for j in range(3) if i != j)  # everyone hears everyone
        agents[1]._peer_subs[0].undeclare()  # the lost declaration: 1 no longer hears 0
        t = fly(1.0, t)
        assert not heard(1, 0, t) and agents[1].reconnects == 0
        start = time.monotonic()
        while agents[1].reconnects == 0 and time.monotonic() - start < DEAF_PEER_S + 5.0:
            t = fly(0.2, t)
        assert agents[1].reconnects == 1, "agent 1 did not dial again"
        assert "agent 0 unheard" in agents[1].reconnect_log[0]["why"], agents[1].reconnect_log
        end = time.monotonic() + 5.0
        while not heard(1, 0, t) and time.monotonic() < end:
            t = fly(0.2, t)
        assert heard(1, 0, t) and heard(0, 1, t), "agent 1 hears agent 0 again after its redial"
        assert agents[1].reconnects == 1  # one dial was enough; it did not go on dialling
    finally:
        for a in agents:
            a.close()


@pytest.mark.serial  # real Zenoh sessions, timed
def test_a_world_waiting_for_agents_names_them_and_an_unheard_agent_dials_again():
    """Before the start the world says, every second, whom it has not heard yet (CONTROL "waiting"). An
    agent that has announced itself for WORLD_UNHEARD_S while the world kept saying it waits for this very
    agent knows the world is deaf to it (a declaration lost on a ``udp/`` link: the world waited its whole
    minute for one agent in 2 of 10 runs across hosts) and dials again; "waiting" for another agent, or a
    stale one, is no reason. Real World and Agent sessions on loopback."""
    from rotorswarm.formation.case import grid_start
    from rotorswarm.swarm.agent import WORLD_UNHEARD_S, Agent
    from rotorswarm.swarm.config import SwarmConfig
    from rotorswarm.swarm.launch import free_base_port
    from rotorswarm.swarm.messages import CONTROL_WAITING
    from rotorswarm.swarm.world import World

    shape = {"type": "circle", "center": [0, 0], "radius": 1.0}
    cfg = SwarmConfig(
        n=3, shape=shape, start=grid_start(3, 1.0).tolist(), base_port=free_base_port(3), transport="tcp+udp"
    )
    world = World(cfg, logging.getLogger("test-world"))
    agent = Agent(cfg, 1, logging.getLogger("test-agent-1"))
    try:
        time.sleep(1.0)  # the session's links
        agent._send_state(-1.0, np.zeros(3), np.zeros(3))  # agent 1 says it is here; 0 and 2 never do
        missing = world.wait_for_agents(timeout=2.5)
        assert missing == [0, 2]
        # The world said it waited for 0 and 2, never for 1 (which it heard): agent 1 has no reason to dial.
        assert agent.world_waits_for == {0, 2} and agent._unheard is None
        agent._announcing_since = time.monotonic() - 10.0
        agent._check_link(time.monotonic())
        assert agent.reconnects == 0
    finally:
        world.close()
    # Now the world is deaf to agent 1: it keeps saying it waits for it.
    now = time.monotonic()
    try:
        from types import SimpleNamespace

        import zenoh

        waiting = encode(Kind.CONTROL, 0, 9, 0.0, time.time(), 0xABC, np.array([CONTROL_WAITING, 1.0]))
        agent._on_control(SimpleNamespace(payload=zenoh.ZBytes(waiting)))
        first = agent._unheard
        assert first is not None
        agent._check_link(first[1] + 0.5)
        assert agent.reconnects == 0  # said once, just now
        agent._unheard = (now - WORLD_UNHEARD_S - 0.5, now)  # … and for WORLD_UNHEARD_S all along
        agent._check_link(now + 0.1)
        assert agent.reconnects == 1, agent.reconnect_log
        assert "waiting for me" in agent.reconnect_log[-1]["why"]
        assert agent._unheard is None  # a new session: the count starts again
        agent._reconnect_ok_at = 0.0
        agent._announcing_since = now - 10.0
        agent._unheard = (now - 10.0, now - 2.5)  # the world stopped saying so 2.5 s ago: it heard us
        agent._check_link(now)
        assert agent.reconnects == 1
    finally:
        agent.close()
