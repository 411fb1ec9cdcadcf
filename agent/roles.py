"""Roles: one certificate per process, Zenoh access control by certificate name.

A run with ``[auth] roles = true`` gives every process a role: ``world``,
``agent-<k>``, ``viewer`` and ``launcher`` (the demo's own follower). Each role
has a private key and a certificate signed by a certificate authority made for
the run, whose common name is the role. Every link is mutual TLS
(``transport/link/tls`` with ``enable_mtls``), so each side of every link knows
the other's role, whichever side connected; user/password identity cannot do
that in a mesh, since it only authenticates the connecting side.

Every peer's configuration holds the same access control list, enforced by
Zenoh on what arrives (``ingress``), with ``default_permission = "deny"``:

- ``put`` on ``<prefix>/world/**`` only from ``world``;
- ``put`` on ``<prefix>/agent/<k>/**`` and ``<prefix>/edge/<k>/*`` only from
  ``agent-<k>``;
- nothing at all from ``viewer`` and ``launcher`` but the subscriptions and
  liveliness they need to watch;
- per role only the declarations, queries, replies and liveliness tokens it
  uses (only ``world`` may declare the queryable ``world/run``; ``agent-<k>``
  subscribes to its own fixes and in-edges).

What leaves a peer (``egress``) is allowed on the run's keys: a process trusts
itself, and every receiver checks what it is sent. What Zenoh drops never
reaches the process; what reaches it is validated by :mod:`agent.codec` as
always.

Zenoh cannot check what a *relayed* message says about its origin: any agent
may relay another's flooding item. So each agent also gets an Ed25519 signing
key, and every agent the public keys of all: an item is signed by its origin
and checked by every receiver (:mod:`agent.signing`).
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec, ed25519
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from agent.errors import ConfigError
from agent.keys import access_grants

#: The roles that are not agents (a router only in client mode).
WORLD, VIEWER, LAUNCHER, ROUTER = "world", "viewer", "launcher", "router"
#: The file of every agent's public signing key (hex), beside the role files.
PUBLIC_KEYS_FILE = "signing-keys.json"
#: The CA's own folder: its key signs certificates and no process needs it.
CA_FOLDER = "ca"
#: Every Zenoh message kind an access control rule can name.
MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
            "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
#: How long the certificates of a run are valid.
VALID_DAYS = 30


def agent_role(index: int) -> str:
    """``agent-<k>``: the role (and certificate common name) of agent ``index``."""
    return f"agent-{index}"


def roles(agents: int, router: bool = False) -> list[str]:
    """Every role of a run of ``agents`` agents, the world first (the router last)."""
    return [WORLD, *(agent_role(k) for k in range(agents)), VIEWER, LAUNCHER,
            *([ROUTER] if router else [])]


def _rule(name: str, messages: Iterable[str], keys: Iterable[str],
          flows: tuple[str, ...] = ("ingress",)) -> dict[str, Any]:
    return {"id": name, "messages": list(messages), "flows": list(flows),
            "permission": "allow", "key_exprs": list(keys)}


def _grants(role: str, prefix: str) -> dict[str, list[str]]:
    """Message kind -> the key expressions ``role`` may send it on (what it needs)."""
    if role == WORLD:
        return access_grants(prefix, "world")
    if role in (VIEWER, LAUNCHER):
        return access_grants(prefix, "watcher")
    if role == ROUTER:
        # it forwards what its own access control admitted from each client
        return {message: [f"{prefix}/**"] for message in MESSAGES}
    return access_grants(prefix, "agent", int(role.removeprefix("agent-")))


def access_control(agents: int, prefix: str = "flowswarm/*",
                   router: bool = False) -> dict[str, Any]:
    """The access control list every peer of a run holds (Zenoh's ``access_control``).

    Parameters
    ----------
    agents : int
        How many agents the run has.
    prefix : str
        The run's key prefix (``flowswarm/<run-id>``); ``flowswarm/*`` admits
        any run id.
    router : bool
        Client mode through a router: the router holds the same list (it checks
        each client on what the client sends it), and a client admits from the
        router what the router forwards.

    Returns
    -------
    dict
        ``enabled``, ``default_permission = "deny"``, and one subject (a
        certificate common name), one policy and its rules per role.
    """
    rules, subjects, policies = [], [], []
    everyone = roles(agents, router)
    for role in everyone:
        names = []
        for message, keys in _grants(role, prefix).items():
            rules.append(_rule(f"{role}:{message}", [message], keys))
            names.append(f"{role}:{message}")
        subjects.append({"id": role, "cert_common_names": [role]})
        policies.append({"id": role, "rules": names, "subjects": [role]})
    rules.append(_rule("egress", MESSAGES, [f"{prefix}/**"], flows=("egress",)))
    subjects.append({"id": "anyone", "cert_common_names": everyone})
    policies.append({"id": "egress", "rules": ["egress"], "subjects": ["anyone"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def tls_section(role: str) -> dict[str, Any]:
    """``transport/link/tls`` of ``role``: mutual TLS with the run's CA, names not checked.

    The paths are file names beside the configuration; a process takes them from
    the configuration's folder (:func:`agent.transport.zenoh_config`), so the
    folder can be moved.
    """
    return {"root_ca_certificate": "ca.pem",
            "listen_private_key": f"{role}.key", "listen_certificate": f"{role}.pem",
            "connect_private_key": f"{role}.key", "connect_certificate": f"{role}.pem",
            "enable_mtls": True,
            # the common names are roles, not host names
            "verify_name_on_connect": False}


#: The keys of ``transport/link/tls`` that hold file paths.
TLS_PATH_KEYS = ("root_ca_certificate", "listen_private_key", "listen_certificate",
                 "connect_private_key", "connect_certificate")


def role_config(role: str, agents: int, prefix: str, router: bool = False) -> dict[str, Any]:
    """The Zenoh configuration of one role: its TLS files and the run's access control
    (with ``router``: the router's in router mode, everyone else's in client mode)."""
    mode = "router" if role == ROUTER else "client" if router else "peer"
    return {"mode": mode,
            # nowhere unless --listen says where: Zenoh's default is plain tcp/[::]:0 on
            # every interface, where a peer has no certificate and the access control
            # denies it everything
            "listen": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"tls": tls_section(role)}},
            "access_control": access_control(agents, prefix, router)}


@dataclass(frozen=True)
class Made:
    """What :func:`make_credentials` wrote.

    Attributes
    ----------
    directory : Path
        The folder of the role files.
    roles : tuple of str
        Every role, the world first.
    ca_key : Path
        The CA's private key: keep it off every host of the run.
    """

    directory: Path
    roles: tuple[str, ...]
    ca_key: Path

    def config(self, role: str) -> Path:
        """``<role>.json5``: the file ``--zenoh-config`` takes."""
        return self.directory / f"{role}.json5"


def _name(common_name: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)])


def _write_private(path: Path, data: bytes) -> None:
    descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, "wb") as handle:
        handle.write(data)
    os.chmod(path, 0o600)  # also when the file existed with wider permissions


def _private_pem(key: ec.EllipticCurvePrivateKey | ed25519.Ed25519PrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _certificate(subject: str, public_key: ec.EllipticCurvePublicKey, issuer: x509.Name,
                 signer: ec.EllipticCurvePrivateKey, authority: bool) -> x509.Certificate:
    now = datetime.datetime.now(datetime.UTC)
    builder = (x509.CertificateBuilder().subject_name(_name(subject)).issuer_name(issuer)
               .public_key(public_key).serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=5))
               .not_valid_after(now + datetime.timedelta(days=VALID_DAYS)))
    if authority:
        builder = builder.add_extension(x509.BasicConstraints(ca=True, path_length=0),
                                        critical=True)
        builder = builder.add_extension(x509.KeyUsage(
            digital_signature=True, key_cert_sign=True, crl_sign=True,
            content_commitment=False, key_encipherment=False, data_encipherment=False,
            key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
    else:
        builder = builder.add_extension(x509.BasicConstraints(ca=False, path_length=None),
                                        critical=True)
        # a name the TLS stack accepts; names are not checked (verify_name_on_connect off)
        builder = builder.add_extension(x509.SubjectAlternativeName(
            [x509.DNSName(subject), x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]),
            critical=False)
        builder = builder.add_extension(x509.ExtendedKeyUsage(
            [ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
    return builder.sign(signer, hashes.SHA256())


def _pem(certificate: x509.Certificate) -> bytes:
    return certificate.public_bytes(serialization.Encoding.PEM)


def make_credentials(directory: Path | str, agents: int, prefix: str = "flowswarm/*",
                     router: bool = False) -> Made:
    """Make a fresh CA, one certificate and Zenoh configuration per role, and signing keys.

    Writes, in ``directory``:

    - ``ca.pem``: the run's CA certificate (every process needs it);
    - per role, ``<role>.key`` (mode 0600), ``<role>.pem`` and ``<role>.json5``;
    - per agent, ``agent-<k>.signing.key`` (Ed25519, mode 0600), and
      ``signing-keys.json`` with every agent's public key;
    - ``ca/ca.key`` (mode 0600): needed by no process; keep it off the run's hosts;
    - ``README.txt``: which files go to which host.

    Parameters
    ----------
    directory : Path or str
        Created if missing; files of an earlier call are replaced.
    agents : int
        How many agents (1 to 100000).
    prefix : str
        The key prefix the access control covers: ``flowswarm/<run-id>`` for one
        run, ``flowswarm/*`` (the default) for any run id.
    router : bool
        Client mode: one more role, ``router`` (``flowswarm router --zenoh-config
        router.json5``), and every other role's configuration in client mode.

    Raises
    ------
    ConfigError
        ``agents`` out of range, or ``directory`` cannot be written.
    """
    if isinstance(agents, bool) or not isinstance(agents, int) or not 1 <= agents <= 100_000:
        raise ConfigError(f"agents must be an integer from 1 to 100000, got {agents!r}")
    directory = Path(directory)
    try:
        (directory / CA_FOLDER).mkdir(parents=True, exist_ok=True)
        return _write_all(directory, agents, prefix, router)
    except OSError as error:
        raise ConfigError(f"cannot write credentials to {directory}: {error}") from None


def _write_all(directory: Path, agents: int, prefix: str, router: bool) -> Made:
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_certificate = _certificate("flowswarm run CA", ca_key.public_key(),
                                  _name("flowswarm run CA"), ca_key, authority=True)
    _write_private(directory / CA_FOLDER / "ca.key", _private_pem(ca_key))
    (directory / "ca.pem").write_bytes(_pem(ca_certificate))
    everyone = roles(agents, router)
    for role in everyone:
        key = ec.generate_private_key(ec.SECP256R1())
        _write_private(directory / f"{role}.key", _private_pem(key))
        (directory / f"{role}.pem").write_bytes(_pem(_certificate(
            role, key.public_key(), ca_certificate.subject, ca_key, authority=False)))
        text = json.dumps(role_config(role, agents, prefix, router), indent=1)
        (directory / f"{role}.json5").write_text(
            f"// flowswarm role {role}: give it to this process with --zenoh-config\n{text}\n")
    public = {}
    for k in range(agents):
        signing = ed25519.Ed25519PrivateKey.generate()
        _write_private(directory / f"{agent_role(k)}.signing.key", _private_pem(signing))
        public[agent_role(k)] = signing.public_key().public_bytes(
            serialization.Encoding.Raw, serialization.PublicFormat.Raw).hex()
    (directory / PUBLIC_KEYS_FILE).write_text(json.dumps(public, indent=1) + "\n")
    (directory / "README.txt").write_text(_readme(agents, prefix, router))
    return Made(directory, tuple(everyone), directory / CA_FOLDER / "ca.key")


def _readme(agents: int, prefix: str, router: bool) -> str:
    last = agent_role(agents - 1)
    if router:
        where = """Client mode: the router listens, every other process connects to it.

  flowswarm router --zenoh-config router.json5 --listen tls/0.0.0.0:7447
  flowswarm world --zenoh-config world.json5 --connect tls/<router>:7447 ...
  flowswarm agent --id 3 --zenoh-config agent-3.json5 --connect tls/<router>:7447 ..."""
        router_line = "\n  router host:       router.json5 router.key router.pem"
    else:
        where = """Every process listens on its own host (tls/<this host's address>:0 for a free
port) and connects to the world:

  flowswarm world --zenoh-config world.json5 --listen tls/0.0.0.0:7447 ...
  flowswarm agent --id 3 --zenoh-config agent-3.json5 --listen tls/<host>:0 \\
      --connect tls/<world>:7447 ...
  flowswarm agents --ids 0-5 --credentials <folder> --listen tls/<host>:0 \\
      --connect tls/<world>:7447 ...

Without --listen a process listens on tls/127.0.0.1:0, which only this machine
reaches."""
        router_line = ""
    return f"""flowswarm credentials: {agents} agents, keys under {prefix}

Every host gets ca.pem and {PUBLIC_KEYS_FILE}, and, for each process it runs,
that role's files, kept together in one folder:

  world host:        world.json5 world.key world.pem
  agent k's host:    agent-<k>.json5 agent-<k>.key agent-<k>.pem agent-<k>.signing.key
                     (agent-0 ... {last})
  viewer host:       viewer.json5 viewer.key viewer.pem
  demo launcher:     launcher.json5 launcher.key launcher.pem{router_line}

Every process's run description says [auth] roles = true (or --set auth.roles=true),
and its run id is covered by these keys ({prefix}). Start each process with
--zenoh-config <folder>/<role>.json5 and tls/ endpoints.

{where}

The .key files are private (mode 0600): copy them only to the host of their role.
ca/ca.key signs certificates; no process needs it. Keep it off the run's hosts
(or delete it): whoever holds it can make any role.
"""


def certificate_role(path: Path) -> str:
    """The common name of the certificate in ``path`` (a role).

    Raises
    ------
    ConfigError
        The file is missing or holds no certificate with a common name.
    """
    try:
        certificate = x509.load_pem_x509_certificate(path.read_bytes())
        names = certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    except (OSError, ValueError) as error:
        raise ConfigError(f"certificate {path} cannot be read: {error}") from None
    if not names:
        raise ConfigError(f"certificate {path} has no common name (a role)")
    return str(names[0].value)


__all__ = ["LAUNCHER", "ROUTER", "VIEWER", "WORLD", "Made", "access_control", "agent_role",
           "certificate_role", "make_credentials", "role_config",
           "roles"]
