"""Authenticated swarm links (rotorswarm.swarm.security, issue #20 item 2): the swarm's keys, and real
Zenoh sessions on 127.0.0.1 showing that a session without the swarm's certificate gets and delivers
nothing, and that one holding an agent's certificate can put only on that agent's keys.

Every check of a message that must *not* arrive is made after a message sent later on the same link did
arrive (a positive control), so that a link that simply never came up cannot pass the test."""

from __future__ import annotations

import argparse
import json
import stat
import threading
import time
from pathlib import Path

import pytest

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("cryptography")

from cryptography import x509  # noqa: E402
from cryptography.exceptions import InvalidSignature  # noqa: E402
from cryptography.hazmat.primitives.asymmetric import ec  # noqa: E402
from cryptography.x509.oid import NameOID  # noqa: E402

from rotorswarm.errors import ConfigError  # noqa: E402
from rotorswarm.swarm.config import SwarmConfig  # noqa: E402
from rotorswarm.swarm.security import (  # noqa: E402
    access_control,
    identity,
    make_keys,
    make_swarm_keys,
    roles,
    session_security,
)
from rotorswarm.swarm.transport import key, open_session  # noqa: E402

PORT = 7900  # this file's ports: 7900-7929 (no other test uses them)
SETTLE_S = 0.5  # after the positive control arrived: time for a forbidden message to arrive if it could
WAIT_S = 15.0  # for links to come up on a busy machine


def _cfg(n: int = 3, **kw) -> SwarmConfig:
    spec = {"type": "circle", "center": [0.0, 0.0], "radius": 1.2}
    start = [[float(i), 0.0, 0.0] for i in range(n)]
    return SwarmConfig(n=n, shape=spec, start=start, **kw)


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("keys")
    make_swarm_keys(_cfg(3), folder)
    return folder


class Sessions:
    """Opened Zenoh sessions, all closed at the end of a test."""

    def __init__(self) -> None:
        self.open: list = []

    def add(self, session):
        self.open.append(session)
        return session

    def close(self) -> None:
        for s in reversed(self.open):
            s.close()


@pytest.fixture
def sessions():
    s = Sessions()
    yield s
    s.close()


class Got:
    """Payloads received by subscribers, per key expression, from Zenoh's threads."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.by_key: dict[str, list[bytes]] = {}

    def __call__(self, sample) -> None:
        with self.lock:
            self.by_key.setdefault(str(sample.key_expr), []).append(sample.payload.to_bytes())

    def total(self) -> int:
        with self.lock:
            return sum(map(len, self.by_key.values()))

    def count(self, k: str, payload: bytes | None = None) -> int:
        with self.lock:
            got = self.by_key.get(k, [])
            return len(got) if payload is None else sum(p == payload for p in got)


def _until(cond, send, timeout: float = WAIT_S) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        send()
        if cond():
            return True
        time.sleep(0.05)
    return cond()


def _raw_session(connect: list[str], items: dict[str, str]):
    """A session configured by hand: what an intruder without the swarm's keys can do."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    for k, v in items.items():
        conf.insert_json5(k, v)
    return zenoh.open(conf)


# -- (a) the keys ------------------------------------------------------------------------------------------
def test_swarm_keys_make_a_ca_and_one_certificate_per_process(tmp_path):
    from rotorswarm.cli.swarm import cmd_swarm

    cfg = _cfg(3, endpoints={"2": "tcp/10.0.0.7:7503"})
    cfg.save(tmp_path / "config.json")
    out = tmp_path / "k"
    args = argparse.Namespace(action="keys", config=str(tmp_path / "config.json"), out=str(out), days=30, run=None)
    assert cmd_swarm(args) == 0

    names = roles(3)
    assert names == ["world", "agent-0", "agent-1", "agent-2", "operator"]
    assert stat.S_IMODE(out.stat().st_mode) == 0o700
    ca = x509.load_pem_x509_certificate((out / "ca.pem").read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for name in ["ca", *names]:
        assert stat.S_IMODE((out / f"{name}.key").stat().st_mode) == 0o600, name
    for name in names:
        cert = x509.load_pem_x509_certificate((out / f"{name}.pem").read_bytes())
        assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == name
        cert.verify_directly_issued_by(ca)  # raises if the chain does not verify
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert {str(ip) for ip in san.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.0.0.7"}
        from cryptography.hazmat.primitives.serialization import load_pem_private_key

        private = load_pem_private_key((out / f"{name}.key").read_bytes(), None)
        assert private.public_key().public_numbers() == cert.public_key().public_numbers()
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca

    # A certificate of another CA with an agent's name does not verify against this swarm's CA.
    other = tmp_path / "other"
    make_keys(other, ["agent-0"], ["127.0.0.1"])
    forged = x509.load_pem_x509_certificate((other / "agent-0.pem").read_bytes())
    with pytest.raises((ValueError, InvalidSignature)):
        forged.verify_directly_issued_by(ca)
    # The keys are fresh each time: a second run gives another CA key.
    make_keys(other, ["agent-0"], ["127.0.0.1"])
    again = x509.load_pem_x509_certificate((other / "ca.pem").read_bytes())
    assert isinstance(again.public_key(), ec.EllipticCurvePublicKey)
    assert again.public_key().public_numbers() != ca.public_key().public_numbers()


# -- (b) no certificate: nothing in, nothing out -------------------------------------------------------------
def test_a_session_without_the_swarm_certificate_gets_and_delivers_nothing(keys, tmp_path, sessions):
    cfg = _cfg(3, security=True, keys=str(keys), base_port=PORT)
    world_end = cfg.endpoint("world")
    assert world_end == f"tls/127.0.0.1:{PORT}"
    world = sessions.add(open_session(world_end, [], session_security(cfg, "world")))
    at_world = Got()
    world.declare_subscriber(key(cfg.name, "motor", "*"), at_world)
    sensor_pub = world.declare_publisher(key(cfg.name, "sensor", 0))

    # The positive control: agent 0 with its certificate, over TLS.
    agent = sessions.add(open_session(None, [world_end], session_security(cfg, 0)))
    at_agent = Got()
    agent.declare_subscriber(key(cfg.name, "sensor", 0), at_agent)

    other = tmp_path / "other-ca"  # a certificate named agent-0, signed by some other CA
    make_keys(other, ["agent-0"], ["127.0.0.1"])
    tls = "transport/link/tls/"
    intruders = {
        "tcp, no TLS": _raw_session([f"tcp/127.0.0.1:{PORT}"], {}),
        "tls, no client certificate": _raw_session([world_end], {tls + "root_ca_certificate": json.dumps(str(keys / "ca.pem"))}),
        "tls, another CA's agent-0": _raw_session(
            [world_end],
            {
                tls + "root_ca_certificate": json.dumps(str(keys / "ca.pem")),
                tls + "connect_certificate": json.dumps(str(other / "agent-0.pem")),
                tls + "connect_private_key": json.dumps(str(other / "agent-0.key")),
                tls + "enable_mtls": "true",
            },
        ),
    }  # fmt: skip
    heard = {}
    for name, s in intruders.items():
        sessions.add(s)
        heard[name] = Got()
        s.declare_subscriber(key(cfg.name, "sensor", "*"), heard[name])
    motor0 = key(cfg.name, "motor", 0)

    def send() -> None:
        for name, s in intruders.items():  # before the genuine messages, on links that would be as fast
            s.put(motor0, name.encode())
        sensor_pub.put(b"sensor")
        agent.put(motor0, b"genuine")

    ok = _until(lambda: at_agent.count(key(cfg.name, "sensor", 0)) > 0 and at_world.count(motor0, b"genuine") > 0, send)
    assert ok, "the genuine agent never linked to the world over TLS"
    t_end = time.monotonic() + SETTLE_S
    while time.monotonic() < t_end:
        send()
        time.sleep(0.05)
    for name in intruders:
        assert at_world.count(motor0, name.encode()) == 0, f"the world took a motor command from: {name}"
        assert heard[name].total() == 0, f"sensor data reached: {name}"
    assert at_world.count(motor0, b"genuine") > 0


# -- (c) an agent's certificate: its own keys only ----------------------------------------------------------
def test_an_agent_certificate_puts_only_on_that_agent_keys(keys, sessions):
    cfg = _cfg(3, security=True, keys=str(keys), base_port=PORT + 10)
    world = sessions.add(open_session(cfg.endpoint("world"), [], session_security(cfg, "world")))
    agent1 = sessions.add(open_session(cfg.endpoint(1), [cfg.endpoint("world")], session_security(cfg, 1)))
    at_world, at_agent1 = Got(), Got()
    for k in ("motor/*", "state/*", "operator/command"):
        world.declare_subscriber(key(cfg.name, *k.split("/")), at_world)
    for k in ("state/*", "operator/command", "control"):
        agent1.declare_subscriber(key(cfg.name, *k.split("/")), at_agent1)

    # Agent 0's certificate and key, in a session that sets no access control of its own (an attacker
    # holding the files), linked to the world and to agent 1; and the genuine operator.
    stolen = identity(keys, "agent-0")
    assert stolen.access_control is None
    rogue = sessions.add(open_session(None, [cfg.endpoint("world"), cfg.endpoint(1)], stolen))
    ends = [cfg.endpoint("world"), cfg.endpoint(1)]
    operator = sessions.add(open_session(None, ends, session_security(cfg, "operator")))

    state0, motor0, motor1 = key(cfg.name, "state", 0), key(cfg.name, "motor", 0), key(cfg.name, "motor", 1)
    command, control = key(cfg.name, "operator", "command"), key(cfg.name, "control")

    def send() -> None:
        rogue.put(motor1, b"forged motor")  # the forbidden ones first
        rogue.put(command, b"forged command")
        rogue.put(control, b"forged stop")
        rogue.put(state0, b"state")
        rogue.put(motor0, b"own motor")
        operator.put(command, b"genuine command")

    def all_arrived() -> bool:
        return (
            at_agent1.count(state0, b"state") > 0
            and at_world.count(motor0, b"own motor") > 0
            and at_agent1.count(command, b"genuine command") > 0
            and at_world.count(command, b"genuine command") > 0
        )

    assert _until(all_arrived, send), f"links did not come up: world {at_world.by_key}, agent 1 {at_agent1.by_key}"
    t_end = time.monotonic() + SETTLE_S
    while time.monotonic() < t_end:
        send()
        time.sleep(0.05)
    assert at_world.count(state0, b"state") > 0  # agent 0's state reaches the world too
    assert at_world.count(motor1) == 0, "agent 0's certificate put a motor command for agent 1"
    assert at_world.count(command, b"forged command") == 0
    assert at_agent1.count(command, b"forged command") == 0, "agent 0's certificate put an operator command"
    assert at_agent1.count(control) == 0, "agent 0's certificate put a control message"


def test_each_process_subscribes_only_to_what_it_reads(keys, sessions):
    """Agent 1 cannot read agent 0's sensor stream (its subscription is not declared to the world)."""
    cfg = _cfg(3, security=True, keys=str(keys), base_port=PORT + 20)
    world = sessions.add(open_session(cfg.endpoint("world"), [], session_security(cfg, "world")))
    agent1 = sessions.add(open_session(None, [cfg.endpoint("world")], identity(keys, "agent-1")))  # no ACL of its own
    got = Got()
    agent1.declare_subscriber(key(cfg.name, "sensor", "*"), got)
    pubs = {i: world.declare_publisher(key(cfg.name, "sensor", i)) for i in (0, 1)}

    def send() -> None:
        pubs[0].put(b"for agent 0")
        pubs[1].put(b"for agent 1")

    # agent 1 subscribes to sensor/* which its row does not allow; so it gets nothing …
    t_end = time.monotonic() + 2.0
    while time.monotonic() < t_end:
        send()
        time.sleep(0.05)
    assert got.count(key(cfg.name, "sensor", 0)) == 0
    # … and with its own key it gets its own stream (the link was up all along).
    agent1.declare_subscriber(key(cfg.name, "sensor", 1), got)
    assert _until(lambda: got.count(key(cfg.name, "sensor", 1)) > 0, send)
    t_end = time.monotonic() + SETTLE_S
    while time.monotonic() < t_end:
        send()
        time.sleep(0.05)
    assert got.count(key(cfg.name, "sensor", 0)) == 0, "agent 1 read agent 0's sensor data"


# -- (d) bad security settings ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kw", "field"),
    [
        ({"security": "yes", "keys": "k"}, "security"),
        ({"security": True}, "keys"),
        ({"security": True, "keys": 3}, "keys"),
        ({"security": True, "keys": "k", "endpoints": {"world": "tcp/127.0.0.1:7000"}}, "endpoints.world"),
        ({"endpoints": {"1": 7000}}, "endpoints.1"),
    ],
)
def test_bad_security_settings_are_refused_by_field(kw, field):
    with pytest.raises(ConfigError) as e:
        _cfg(3, **kw)
    assert e.value.field == field


def test_security_settings_in_a_config_file(tmp_path):
    cfg = _cfg(3, security=True, keys="keys")
    assert cfg.endpoint("world").startswith("tls/127.0.0.1:") and cfg.endpoint(2).startswith("tls/")
    assert _cfg(3).endpoint(1).startswith("tcp/")
    path = tmp_path / "swarm" / "config.json"
    path.parent.mkdir()
    cfg.save(path)
    loaded = SwarmConfig.load(path)  # a relative key folder is the one beside the config file
    assert loaded.security and Path(loaded.keys) == (path.parent / "keys").resolve()
    with pytest.raises(ConfigError) as e:  # no keys there yet
        session_security(loaded, "world")
    assert e.value.field == "keys"
    make_swarm_keys(loaded, loaded.keys)
    ids = {w: session_security(loaded, w) for w in ("world", 0, "2", "operator")}
    assert {w: t.role for w, t in ids.items()} == {
        "world": "world",
        0: "agent-0",
        "2": "agent-2",
        "operator": "operator",
    }
    for who in (3, "pilot"):
        with pytest.raises(ConfigError):
            session_security(loaded, who)
    assert session_security(_cfg(3), "world") is None  # security off: plain sessions

    data = json.loads(path.read_text())
    data["security"] = 1
    path.write_text(json.dumps(data))
    with pytest.raises(ConfigError) as e:
        SwarmConfig.load(path)
    assert e.value.field == "security"


def test_the_access_rules_follow_the_key_layout():
    acl = access_control("s", 3, "agent-1")
    assert acl["enabled"] and acl["default_permission"] == "deny"
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects == {r: [r] for r in ("world", "agent-0", "agent-1", "agent-2", "operator")}
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["self-put"]["key_exprs"] == ["rs/s/state/1", "rs/s/motor/1", "rs/s/status/agent-1"]
    assert rules["agent-0-put"]["flows"] == ["ingress"] and "rs/s/motor/0" in rules["agent-0-put"]["key_exprs"]
    assert "rs/s/operator/command" in rules["operator-put"]["key_exprs"]
    agent_puts = [
        k for r in acl["rules"] if r["id"].startswith("agent-") and r["id"].endswith("-put") for k in r["key_exprs"]
    ]
    assert agent_puts and not any("operator" in k or "sensor" in k or "control" in k for k in agent_puts)
    for p in acl["policies"]:
        assert set(p["rules"]) <= set(rules) and set(p["subjects"]) <= set(subjects)


def test_a_secure_swarm_does_not_start_without_every_process_key(tmp_path):
    from rotorswarm.cli.swarm import cmd_swarm
    from rotorswarm.swarm.launch import SwarmProcesses

    keys = tmp_path / "keys"
    cfg = _cfg(3, security=True, keys=str(keys))
    with pytest.raises(ConfigError) as e:
        SwarmProcesses(cfg, tmp_path / "run")
    assert e.value.field == "keys"
    make_keys(keys, roles(2), ["127.0.0.1"])  # agent-2 missing
    with pytest.raises(ConfigError) as e:
        SwarmProcesses(cfg, tmp_path / "run")
    assert e.value.field == "keys" and "agent-2" in str(e.value)
    with pytest.raises(ConfigError) as e:
        cmd_swarm(argparse.Namespace(action="keys", config=None, out=None, days=365, run=None))
    assert e.value.field == "config"


def _used_keys(path: Path) -> dict[str, set[str]]:
    """The key expressions a module publishes on and subscribes to: ``key(swarm, ...)`` calls passed to
    ``declare_publisher``, ``stream_publisher``, ``put`` or ``Status`` (put) and to ``declare_subscriber``
    (read), with every part that is not a literal taken as agent 0 (``i``, ``agent_id``, ``f"agent-{agent_id}"``)."""
    import ast

    def part(node) -> str:
        if isinstance(node, ast.Constant):
            return str(node.value)
        if isinstance(node, ast.JoinedStr):
            return "".join(str(v.value) if isinstance(v, ast.Constant) else "0" for v in node.values)
        return "0"

    used: dict[str, set[str]] = {"put": set(), "read": set()}
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, ast.Call):
            continue
        name = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", "")
        kind = {
            "declare_publisher": "put",
            "stream_publisher": "put",
            "put": "put",
            "Status": "put",
            "declare_subscriber": "read",
        }.get(name)
        for arg in node.args[:2] if kind else ():
            if isinstance(arg, ast.Call) and getattr(arg.func, "id", "") == "key":
                used[kind].add("/".join(["rs", "s", *(part(a) for a in arg.args[1:])]))
    return used


def test_every_key_the_processes_use_is_in_their_access_rules():
    """A new stream in world.py, agent.py, operator.py or the web page needs its row in security.py, or
    a secure swarm silently drops it: this finds it."""
    from rotorswarm.swarm.security import put_keys, read_keys

    src = Path(__file__).resolve().parents[1] / "src" / "rotorswarm"
    modules = {
        "world": ["swarm/world.py"],
        "agent-0": ["swarm/agent.py"],
        "operator": ["swarm/operator.py", "web/live.py"],
    }
    seen = 0
    for role, files in modules.items():
        allowed = {"put": put_keys("s", role), "read": read_keys("s", role)}
        for f in files:
            for kind, keys_used in _used_keys(src / f).items():
                for k in keys_used:
                    seen += 1
                    ok = any(zenoh.KeyExpr(a).includes(zenoh.KeyExpr(k)) for a in allowed[kind])
                    assert ok, f"{f} ({role}) uses {k} ({kind}), which its access rules do not allow"
    assert seen >= 12  # the streams of the key layout were found at all
