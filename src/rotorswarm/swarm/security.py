"""Authenticated swarm links: a swarm certificate authority, one certificate per process, and the Zenoh
TLS and access-control settings that make each process put only its own keys (issue #20, item 2).

Nothing here is cryptography of our own. The keys and certificates are made by ``cryptography``
(X.509, ECDSA P-256); the links are Zenoh's ``tls/`` links with mutual authentication
(``transport/link/tls``: every process proves itself with its certificate, signed by the swarm's CA);
what each process may do is decided by Zenoh's access control (``access_control``), whose subjects are
the peers' certificate common names (``cert_common_names``) and whose default is to deny.

Roles and their keys (``<swarm>`` is the configuration's ``name``; key layout of :mod:`.transport`):

==============  ===========================================  ===========================================
role (CN)       may put                                      may subscribe to
==============  ===========================================  ===========================================
``world``       ``sensor/*``, ``control``, ``status/world``  ``motor/*``, ``state/*``, ``operator/command``
``agent-<i>``   ``state/<i>``, ``motor/<i>``,                ``sensor/<i>``, ``state/*``, ``control``,
                ``status/agent-<i>``                         ``operator/command``
``operator``    ``operator/command``                         ``status/**``, ``sensor/*``, ``state/*``
==============  ===========================================  ===========================================

Every process enforces the table on what it *receives* (ingress: a put or a subscription from a peer
outside the peer's row is dropped) and on what it *sends* (egress: only its own row). Zenoh's access
control also filters subscription declarations, so a subscriber must be allowed to declare itself
towards the publisher (FIELD-NOTES, "Zenoh security"), which the second column does.

Files of a swarm's key folder (``rotorswarm swarm keys``): ``ca.pem`` (the CA's certificate, every
process needs it), ``ca.key`` (the CA's private key, kept where the keys were made, never copied to a
vehicle), and ``<role>.pem`` / ``<role>.key`` per process. Private keys are written mode 0600.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from rotorswarm.errors import ConfigError

if TYPE_CHECKING:
    from rotorswarm.swarm.config import SwarmConfig

CA_NAME = "ca"
KEY_MODE = 0o600
DIR_MODE = 0o700
DEFAULT_DAYS = 365


def roles(n: int) -> list[str]:
    """The certificate common names of a swarm of ``n`` agents: ``world``, ``agent-0`` … ``agent-<n-1>``,
    ``operator``."""
    return ["world", *(f"agent-{i}" for i in range(n)), "operator"]


def role_name(who: str | int) -> str:
    """``"world"``, ``"operator"``, or an agent's id (``3`` or ``"3"``) → ``"agent-3"``; ``"agent-3"`` stays."""
    s = str(who)
    if s in ("world", "operator") or s.startswith("agent-"):
        return s
    if s.isdigit():
        return f"agent-{s}"
    raise ConfigError("role", f"must be world, operator or an agent id, got {who!r}")


def _ks(swarm: str, *parts: object) -> str:
    # The same layout as rotorswarm.swarm.transport.key (not imported: it pulls in numpy and the inbox).
    return "/".join(["rs", swarm, *map(str, parts)])


def put_keys(swarm: str, role: str) -> list[str]:
    """The key expressions ``role`` may publish on (the table of the module's docstring)."""
    if role == "world":
        return [_ks(swarm, "sensor", "*"), _ks(swarm, "control"), _ks(swarm, "status", "world")]
    if role == "operator":
        return [_ks(swarm, "operator", "command")]
    i = role.removeprefix("agent-")
    return [_ks(swarm, "state", i), _ks(swarm, "motor", i), _ks(swarm, "status", role)]


def read_keys(swarm: str, role: str) -> list[str]:
    """The key expressions ``role`` may subscribe to (the table of the module's docstring)."""
    if role == "world":
        return [_ks(swarm, "motor", "*"), _ks(swarm, "state", "*"), _ks(swarm, "operator", "command")]
    if role == "operator":
        return [_ks(swarm, "status", "**"), _ks(swarm, "sensor", "*"), _ks(swarm, "state", "*")]
    i = role.removeprefix("agent-")
    return [_ks(swarm, "sensor", i), _ks(swarm, "state", "*"), _ks(swarm, "control"), _ks(swarm, "operator", "command")]


def _rule(rule_id: str, flow: str, message: str, keys: list[str]) -> dict:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": [message], "key_exprs": keys}


def access_control(swarm: str, n: int, role: str) -> dict:
    """Zenoh's ``access_control`` block for process ``role`` of a swarm of ``n`` agents.

    Default deny. For every peer subject (a certificate common name): ingress ``put`` on that peer's
    own keys and ingress ``declare_subscriber`` on what that peer reads; egress ``put`` on this
    process's own keys and egress ``declare_subscriber`` on what this process reads. A peer whose
    certificate names no role of the swarm matches no subject and gets nothing. Its own role is a subject
    as well, so that a second process holding its certificate is heard like any peer (an agent notices
    another process publishing under its id).
    """
    rules = [
        _rule("self-put", "egress", "put", put_keys(swarm, role)),
        _rule("self-sub", "egress", "declare_subscriber", read_keys(swarm, role)),
    ]
    subjects, policies = [], []
    for peer in roles(n):  # its own role too: a second process with its id is then heard (and refused)
        rules.append(_rule(f"{peer}-put", "ingress", "put", put_keys(swarm, peer)))
        rules.append(_rule(f"{peer}-sub", "ingress", "declare_subscriber", read_keys(swarm, peer)))
        subjects.append({"id": peer, "cert_common_names": [peer]})
        own = ["self-put", "self-sub", f"{peer}-put", f"{peer}-sub"]
        policies.append({"id": f"{peer}-policy", "subjects": [peer], "rules": own})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


@dataclass(frozen=True)
class TlsIdentity:
    """What a process needs to open an authenticated Zenoh session: the swarm CA's certificate, its own
    certificate and private key (PEM files), and its access-control block (JSON text, ``None``: no
    access control — a test's stand-in for a peer that configured none)."""

    role: str
    ca: Path
    cert: Path
    key: Path
    access_control: str | None = None

    def zenoh_items(self) -> list[tuple[str, str]]:
        """``(key, JSON5 value)`` pairs to insert into a ``zenoh.Config``: mutual TLS on ``tls/`` links
        (the same certificate to listen and to connect), and the access control."""
        tls = "transport/link/tls/"
        items = [
            (tls + "root_ca_certificate", json.dumps(str(self.ca))),
            (tls + "listen_certificate", json.dumps(str(self.cert))),
            (tls + "listen_private_key", json.dumps(str(self.key))),
            (tls + "connect_certificate", json.dumps(str(self.cert))),
            (tls + "connect_private_key", json.dumps(str(self.key))),
            (tls + "enable_mtls", "true"),
        ]
        if self.access_control is not None:
            items.append(("access_control", self.access_control))
        return items


def identity(keys: str | Path, role: str, acl: dict | None = None) -> TlsIdentity:
    """The :class:`TlsIdentity` of ``role`` from a key folder, its files checked (``ConfigError("keys")``)."""
    folder = Path(keys)
    ca, cert, key = folder / f"{CA_NAME}.pem", folder / f"{role}.pem", folder / f"{role}.key"
    for f in (ca, cert, key):
        if not f.is_file():
            raise ConfigError("keys", f"no {f.name} in {folder}: make the keys with `rotorswarm swarm keys`")
    return TlsIdentity(role, ca.resolve(), cert.resolve(), key.resolve(), None if acl is None else json.dumps(acl))


def session_security(cfg: SwarmConfig, who: str | int) -> TlsIdentity | None:
    """What process ``who`` (``"world"``, ``"operator"`` or an agent id) passes to
    :func:`rotorswarm.swarm.transport.open_session` as ``tls``: ``None`` when the swarm's ``security``
    is off, else its certificate, key and access control from the config's ``keys`` folder."""
    if not cfg.security:
        return None
    role = role_name(who)
    if role.startswith("agent-") and not 0 <= int(role.removeprefix("agent-")) < cfg.n:
        raise ConfigError("id", f"agent {role} is not in a swarm of {cfg.n}")
    return identity(cfg.keys, role, access_control(cfg.name, cfg.n, role))


# -- making the keys ----------------------------------------------------------------------------------------
def endpoint_host(endpoint: str) -> str:
    """``"tls/10.0.0.2:7501"`` → ``"10.0.0.2"`` (``"tls/[::1]:7501"`` → ``"::1"``)."""
    _, _, addr = endpoint.partition("/")
    host = addr.rsplit(":", 1)[0] if ":" in addr else addr
    return host.strip("[]")


def config_hosts(cfg: SwarmConfig) -> list[str]:
    """Every host a process of the swarm is reached at: ``host`` and the hosts of ``endpoints``."""
    hosts = [cfg.host] + [endpoint_host(e) for e in cfg.endpoints.values()]
    return sorted(set(hosts))


def _san(hosts: list[str]):
    from cryptography import x509

    names: list[x509.GeneralName] = []
    for h in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            names.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(names)


def _key_usage(ca: bool):
    """Signatures (the TLS handshake); a CA also signs certificates and revocation lists."""
    from cryptography import x509

    return x509.KeyUsage(
        digital_signature=True,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=ca,
        crl_sign=ca,
        encipher_only=False,
        decipher_only=False,
    )


def _write_private(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, KEY_MODE)
    try:
        os.fchmod(fd, KEY_MODE)  # also when the file was already there with another mode
        os.write(fd, data)
    finally:
        os.close(fd)


def _pem_key(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )


def make_keys(
    out: str | Path,
    names: list[str],
    hosts: list[str],
    swarm: str = "swarm",
    days: int = DEFAULT_DAYS,
) -> dict[str, Path]:
    """Make a swarm CA and one certificate and private key per name in folder ``out``.

    Each certificate: subject CN = its name (the role Zenoh's access control matches), subjectAltName
    the IP addresses (or DNS names) of ``hosts`` (what a TLS client checks the listener against), both
    server and client authentication (every peer does both), signed by the CA, valid ``days`` days.
    Keys are ECDSA P-256, PKCS#8 PEM, written mode 0600; the folder is made mode 0700.

    Returns
    -------
    dict
        ``{"ca": ca.pem, "<name>": <name>.pem, ...}``: the certificate files.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    if not names:
        raise ConfigError("names", "at least one process needs a certificate")
    if not hosts:
        raise ConfigError("host", "the certificates need the host(s) the processes are reached at")
    if not (isinstance(days, int) and days >= 1):
        raise ConfigError("days", f"must be a whole number of days ≥ 1, got {days!r}")
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, DIR_MODE)
    now = dt.datetime.now(dt.UTC)
    start, end = now - dt.timedelta(minutes=5), now + dt.timedelta(days=days)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"rotorswarm {swarm} CA")])
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    ca_cert = (
        x509.CertificateBuilder()
        .subject_name(ca_name)
        .issuer_name(ca_name)
        .public_key(ca_key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(
            _key_usage(ca=True),
            critical=True,
        )
        .add_extension(ca_ski, critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    _write_private(folder / f"{CA_NAME}.key", _pem_key(ca_key))
    (folder / f"{CA_NAME}.pem").write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    out_files = {CA_NAME: folder / f"{CA_NAME}.pem"}

    san = _san(hosts)
    aki = x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski)
    for name in names:
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_name)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(start)
            .not_valid_after(end)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(
                _key_usage(ca=False),
                critical=True,
            )
            .add_extension(
                x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                critical=False,
            )
            .add_extension(san, critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .add_extension(aki, critical=False)
            .sign(ca_key, hashes.SHA256())
        )
        _write_private(folder / f"{name}.key", _pem_key(key))
        (folder / f"{name}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        out_files[name] = folder / f"{name}.pem"
    return out_files


def make_swarm_keys(cfg: SwarmConfig, out: str | Path, days: int = DEFAULT_DAYS) -> dict[str, Path]:
    """:func:`make_keys` for every process of ``cfg`` (world, agents, operator) and the hosts of its
    endpoints (``rotorswarm swarm keys``, and ``swarm up`` when ``security`` is on)."""
    return make_keys(out, roles(cfg.n), config_hosts(cfg), swarm=cfg.name, days=days)
