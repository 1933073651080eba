"""``lunaa secure init DIR``: a lab CA, certificates, credentials and Zenoh configs, in one go.

What it writes (docs/SECURITY.md explains why each exists):

- ``ca.pem`` (the lab CA certificate; give it to every host and browser) and ``ca-key.pem``
  (the CA's private key: only ``secure init`` needs it);
- ``router-cert.pem`` / ``router-key.pem``: the Zenoh router's TLS certificate;
- ``https-cert.pem`` / ``https-key.pem``: the study server's HTTPS certificate;
  both certificates name the ``--hosts``, ``localhost`` and ``127.0.0.1``;
- ``credentials.txt``: one random ``user:password`` per role (:data:`ROLES`), the router's
  usrpwd dictionary;
- ``router.json5``: TLS listener, usrpwd dictionary, deny-by-default access control
  (:func:`acl`);
- ``<role>.json5`` for each role: a client config with TLS against the CA (inside the file,
  base64) and the role's credentials: the one file a role's host needs.

Every file is 0600 and the directory 0700. A second run refuses to overwrite without ``force``.
The other commands find their file with :func:`role_config` (``--secure DIR``).
"""

from __future__ import annotations

import argparse
import base64
import datetime
import functools
import importlib
import ipaddress
import json
import os
import secrets
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from services.cli import UsageError
from services.common.keys import (
    PLAY_PREFIX,
    PLAYS_CHUNK,
    ROOT,
    SERVICES_CHUNK,
    STATIONS_CHUNK,
    TOPICS,
    Topic,
    liveliness_wildcard,
    resend_key_expr,
    topic_wildcard,
)

#: The services: each a credential, a client config and the puts of PROTOCOL.md's table.
SERVICE_ROLES: tuple[str, ...] = ("learner", "robot_sim", "cue_fusion", "study_server")
#: The commands that speak on the bus, each with a credential and a config of its own
#: (``lunaa play --secure DIR`` loads ``play.json5``, ``lunaa simulate`` ``simulate.json5``).
TOOL_ROLES: tuple[str, ...] = ("play", "simulate")
#: Every Zenoh role with a credential and a client config of its own.
ROLES: tuple[str, ...] = SERVICE_ROLES + TOOL_ROLES
#: The session ids ``lunaa play`` publishes into start with this (``play-3f9c...``).
REPLAY_PREFIX = PLAY_PREFIX
#: The services whose node module declares what it subscribes to (``SUBSCRIBES``, key
#: expressions built from keys.py) and the topics it puts (``PUBLISHES``): the ACL is made from
#: these declarations (:func:`subscribes`, :func:`puts`; tests/test_acl.py checks it is made of
#: them, and of nothing else). Imported when the ACL is made,
#: not with this module (every ``lunaa`` command imports it).
NODE_MODULES: dict[str, str] = {"learner": "services.learner.node",
                                "robot_sim": "services.robot_sim.node",
                                "cue_fusion": "services.cue_fusion.node"}
#: The study server's puts (the tablet's advice and the experimenter's control go out through
#: it; its recorder acknowledges) and subscriptions (everything: the recorder, the pages).
SERVER_PUTS: tuple[str, ...] = (Topic.CONTROL.value, Topic.ADVICE.value, Topic.ACK.value)
SERVER_SUBSCRIBES: tuple[str, ...] = (f"{ROOT}/**",)
#: The key expressions each command may put: ``lunaa play`` republishes every recorded topic,
#: but only into replay sessions (``lunaa/v1/play-$*/...``), so its credential can never speak
#: into a live session; ``lunaa simulate``'s synthetic faces stand in for the OpenFace adapter,
#: ``face_aus`` only. Neither subscribes to anything; ``play`` holds its play's token
#: (``lunaa/v1/plays/...``) while it plays.
TOOL_PUTS: dict[str, tuple[str, ...]] = {
    "play": tuple(topic_wildcard(t, session=f"{PLAY_PREFIX}$*") for t in TOPICS
                  if t not in (Topic.TABLES, Topic.ACK)),  # acks are not recorded
    "simulate": (topic_wildcard(Topic.FACE_AUS),),
}
#: The roles that keep what they send until the recorder acknowledges it and send it again on
#: ``lunaa/v1/resend/<session>/<topic>`` (services/common/outbox.py): their puts there too.
RESENDERS = tuple(NODE_MODULES)


@functools.cache
def _node(role: str) -> Any:
    return importlib.import_module(NODE_MODULES[role])


def puts() -> dict[str, tuple[str, ...]]:
    """What each service role may put (topics): the "who speaks" table of docs/PROTOCOL.md §2,
    from the nodes' own ``PUBLISHES`` (a test checks the two agree)."""
    out = {role: tuple(str(t) for t in _node(role).PUBLISHES) for role in NODE_MODULES}
    return {**out, "study_server": SERVER_PUTS}


def subscribes() -> dict[str, tuple[str, ...]]:
    """What each service role may subscribe to: the key expressions its node declares
    (``SUBSCRIBES``): the learner control, states, advice, certainty and transitions (no
    pictures), robot_sim its actions and control, cue_fusion advice and its requests, control
    and face frames, each its own acks (``lunaa/v1/*/ack/<service>.$*``); the study server
    everything."""
    out = {role: tuple(_node(role).SUBSCRIBES) for role in NODE_MODULES}
    return {**out, "study_server": SERVER_SUBSCRIBES}


def __getattr__(name: str) -> Any:
    """``PUTS`` and ``SUBSCRIBES``, made from the nodes' declarations when first asked for."""
    if name == "PUTS":
        return puts()
    if name == "SUBSCRIBES":
        return subscribes()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


#: Liveliness families: service tokens, station tokens (docs/PROTOCOL.md §5) and running
#: plays' tokens (``lunaa play``; the study server lists the plays from them).
PLAY_TOKENS = f"{ROOT}/{PLAYS_CHUNK}/**"
LIVELINESS = (f"{ROOT}/{SERVICES_CHUNK}/**", f"{ROOT}/{STATIONS_CHUNK}/**", PLAY_TOKENS)
#: The roles that serve a station (``--station``) and so declare a station token.
STATION_ROLES = ("robot_sim", "cue_fusion")
TABLES = topic_wildcard(Topic.TABLES)
#: File names inside DIR.
CA_CERT, CA_KEY = "ca.pem", "ca-key.pem"
ROUTER_CERT, ROUTER_KEY = "router-cert.pem", "router-key.pem"
HTTPS_CERT, HTTPS_KEY = "https-cert.pem", "https-key.pem"
CREDENTIALS = "credentials.txt"
ROUTER_CONFIG = "router.json5"
#: The router's port in the generated configs (Zenoh's default).
ROUTER_PORT = 7447
CA_DAYS, LEAF_DAYS = 3650, 397


def role_config(secure_dir: str | Path, role: str) -> Path:
    """``DIR/<role>.json5`` (``router`` for the router), refusing a DIR that lacks it."""
    d = Path(secure_dir).expanduser().resolve()
    path = d / f"{role}.json5"
    if not path.is_file():
        if (d / CA_CERT).is_file():  # a lab directory from before this role existed
            raise UsageError(f"--secure {secure_dir}: no {path.name} there (written by a newer "
                             f"`lunaa secure init`); `lunaa secure init {secure_dir} --force` "
                             "with the same --hosts writes it, and new credentials for every "
                             "host (docs/SECURITY.md, rotating)")
        raise UsageError(f"--secure {secure_dir}: no {path.name} there; create the directory "
                         f"with `lunaa secure init {secure_dir}`")
    return path


def https_files(secure_dir: str | Path) -> tuple[Path, Path]:
    """The study server's HTTPS certificate and key in ``DIR``."""
    d = Path(secure_dir).expanduser().resolve()
    cert, key = d / HTTPS_CERT, d / HTTPS_KEY
    for p in (cert, key):
        if not p.is_file():
            raise UsageError(f"--secure {secure_dir}: no {p.name} there; create the directory "
                             f"with `lunaa secure init {secure_dir}`")
    return cert, key


def router_listen(config: Path) -> list[str]:
    """The listen endpoints a router config file names (``router.json5`` is plain JSON)."""
    data = json.loads(config.read_text())
    return list(data.get("listen", {}).get("endpoints", []))


def acl(usernames: dict[str, str]) -> dict[str, Any]:
    """The access-control section: deny by default; each role its puts, its subscriptions,
    its own liveliness tokens (robot_sim and cue_fusion also their station's); every role
    sees liveliness and receives what it subscribed to; the learner answers the tables
    query, the study server asks it; the commands (:data:`TOOL_PUTS`) only put."""
    rules: list[dict[str, Any]] = [
        {"id": "deliver", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "query", "reply", "declare_subscriber",
                      "declare_queryable"],
         "key_exprs": [f"{ROOT}/**"]},
        {"id": "presence", "permission": "allow", "flows": ["ingress", "egress"],
         "messages": ["declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": list(LIVELINESS)},
        {"id": "presence-out", "permission": "allow", "flows": ["egress"],
         "messages": ["liveliness_token"], "key_exprs": list(LIVELINESS)},
        {"id": "tables-answer", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_queryable", "reply"], "key_exprs": [TABLES]},
        {"id": "tables-ask", "permission": "allow", "flows": ["ingress"],
         "messages": ["query"], "key_exprs": [TABLES]},
    ]
    subjects: list[dict[str, Any]] = [{"id": "all", "usernames": sorted(usernames.values())}]
    put_topics, subscriptions = puts(), subscribes()
    policies: list[dict[str, Any]] = [{"id": "all", "rules": ["deliver", "presence",
                                                               "presence-out"],
                                       "subjects": ["all"]}]
    for role in TOOL_ROLES:
        rules.append({"id": f"{role}-put", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put"], "key_exprs": list(TOOL_PUTS[role])})
        own = [f"{role}-put"]
        if role == "play":  # a running play's token (its audience on the dashboard)
            rules.append({"id": "play-token", "permission": "allow", "flows": ["ingress"],
                          "messages": ["liveliness_token"], "key_exprs": [PLAY_TOKENS]})
            own.append("play-token")
        subjects.append({"id": role, "usernames": [usernames[role]]})
        policies.append({"id": role, "rules": own, "subjects": [role]})
    for role in SERVICE_ROLES:
        rules += [
            {"id": f"{role}-put", "permission": "allow", "flows": ["ingress"],
             "messages": ["put"], "key_exprs": [topic_wildcard(t) for t in put_topics[role]]
             + ([resend_key_expr(topic_wildcard(t)) for t in put_topics[role]]
                if role in RESENDERS else [])},
            {"id": f"{role}-sub", "permission": "allow", "flows": ["ingress"],
             "messages": ["declare_subscriber"], "key_exprs": list(subscriptions[role])},
            {"id": f"{role}-token", "permission": "allow", "flows": ["ingress"],
             "messages": ["liveliness_token"],
             "key_exprs": [liveliness_wildcard(role),
                           *([f"{ROOT}/{STATIONS_CHUNK}/*/{role}/*"] if role in STATION_ROLES
                             else [])]},
        ]
        subjects.append({"id": role, "usernames": [usernames[role]]})
        own = [f"{role}-put", f"{role}-sub", f"{role}-token"]
        if role == "learner":
            own.append("tables-answer")
        if role == "study_server":
            own.append("tables-ask")
        policies.append({"id": role, "rules": own, "subjects": [role]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


# --- certificates -----------------------------------------------------------------------------
def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC)


def _pem_key(key: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return bytes(key.private_bytes(serialization.Encoding.PEM,
                                   serialization.PrivateFormat.PKCS8,
                                   serialization.NoEncryption()))


def _pem_cert(cert: Any) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return bytes(cert.public_bytes(serialization.Encoding.PEM))


def make_ca(name: str = "lunaa lab CA") -> tuple[Any, Any]:
    """A new CA: (certificate, private key)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = _now()
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=CA_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                           critical=False)
            .sign(key, hashes.SHA256()))
    return cert, key


def san_names(hosts: Sequence[str]) -> list[str]:
    """The names a certificate is made for: the hosts, ``localhost`` and ``127.0.0.1``."""
    out: list[str] = []
    for h in [*hosts, "localhost", "127.0.0.1"]:
        if h and h not in out:
            out.append(h)
    return out


def make_leaf(ca_cert: Any, ca_key: Any, common_name: str,
              hosts: Sequence[str]) -> tuple[Any, Any]:
    """A server certificate signed by the CA for ``san_names(hosts)``: (certificate, key)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    alt: list[x509.GeneralName] = []
    for name in san_names(hosts):
        try:
            alt.append(x509.IPAddress(ipaddress.ip_address(name)))
        except ValueError:
            alt.append(x509.DNSName(name))
    now = _now()
    ski = ca_cert.extensions.get_extension_for_class(x509.SubjectKeyIdentifier).value
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=LEAF_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False,
                                         key_agreement=True, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False,
                                         decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]),
                           critical=False)
            .add_extension(x509.SubjectAlternativeName(alt), critical=False)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                           critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ski),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    return cert, key


def ca_fingerprint(cert_path: Path) -> str:
    """A certificate's SHA-256 fingerprint as devices show it (``AB:CD:...``)."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    return ":".join(f"{b:02X}" for b in cert.fingerprint(hashes.SHA256()))


def certificate_hosts(cert_path: Path) -> list[str]:
    """The names and addresses a certificate is for (its SANs), in their order."""
    from cryptography import x509

    cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return [str(name.value) for name in san]


# --- the directory ----------------------------------------------------------------------------
def _write(path: Path, data: bytes | str) -> None:
    raw = data.encode() if isinstance(data, str) else data
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(raw)
    os.chmod(path, 0o600)  # an existing file (--force) keeps its old mode otherwise


def _client_config(user: str, password: str, router_host: str,
                   ca_pem: bytes) -> dict[str, Any]:
    """A role's client config, self-contained: the lab CA inside it
    (``root_ca_certificate_base64``, Zenoh 1.x: base64 of the PEM) rather than a file name, so
    the file alone works on any host and from any working directory, for our commands and for
    any other Zenoh program (zenoh-python, zenoh-c, Rust, Zenoh's tools). No client
    certificate: the clients authenticate by their usrpwd credential, the router by its
    certificate (no mutual TLS)."""
    return {
        "mode": "client",
        "connect": {"endpoints": [f"tls/{router_host}:{ROUTER_PORT}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"protocols": ["tls"],
                     "tls": {"root_ca_certificate_base64": base64.b64encode(ca_pem).decode(),
                             "verify_name_on_connect": True}},
            "auth": {"usrpwd": {"user": user, "password": password}},
        },
    }


def _router_config(listen_host: str, usernames: dict[str, str]) -> dict[str, Any]:
    """The router's config (file names relative to DIR, as in :func:`_client_config`; the
    official ``zenohd`` resolves them from its working directory: run it in DIR)."""
    return {
        "mode": "router",
        "listen": {"endpoints": [f"tls/{listen_host}:{ROUTER_PORT}"]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"protocols": ["tls"],
                     "tls": {"root_ca_certificate": CA_CERT,
                             "listen_certificate": ROUTER_CERT,
                             "listen_private_key": ROUTER_KEY}},
            "auth": {"usrpwd": {"dictionary_file": CREDENTIALS}},
        },
        "access_control": acl(usernames),
    }


def files(d: Path) -> list[Path]:
    """Every file :func:`init` writes into ``d``."""
    names = [CA_CERT, CA_KEY, ROUTER_CERT, ROUTER_KEY, HTTPS_CERT, HTTPS_KEY, CREDENTIALS,
             ROUTER_CONFIG, *(f"{r}.json5" for r in ROLES)]
    return [d / n for n in names]


def init(directory: str | Path, hosts: Sequence[str] = (), *, force: bool = False) -> Path:
    """Write the lab's CA, certificates, credentials and configs into ``directory``
    (module docstring). The router's address in the client configs is the first host
    (``localhost`` without hosts); with hosts the router listens on every interface."""
    d = Path(directory).expanduser().resolve()
    existing = [p.name for p in files(d) if p.exists()]
    if existing and not force:
        raise UsageError(f"{d} already holds {', '.join(existing[:3])}"
                         f"{' ...' if len(existing) > 3 else ''}; pass --force to replace "
                         "them (every host then needs the new files)")
    for h in hosts:
        if not h or any(c in h for c in "/: ,") and not _is_ip(h):
            raise UsageError(f"--hosts: {h!r} is not a host name or address")
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    ca_cert, ca_key = make_ca()
    ca_pem = _pem_cert(ca_cert)
    _write(d / CA_CERT, ca_pem)
    _write(d / CA_KEY, _pem_key(ca_key))
    for (cert_name, key_name), cn in (((ROUTER_CERT, ROUTER_KEY), "lunaa router"),
                                      ((HTTPS_CERT, HTTPS_KEY), "lunaa study server")):
        cert, key = make_leaf(ca_cert, ca_key, cn, hosts)
        _write(d / cert_name, _pem_cert(cert))
        _write(d / key_name, _pem_key(key))
    usernames = {role: role for role in ROLES}
    passwords = {role: secrets.token_urlsafe(24) for role in ROLES}
    _write(d / CREDENTIALS, "".join(f"{usernames[r]}:{passwords[r]}\n" for r in ROLES))
    router_host = hosts[0] if hosts else "localhost"
    if ":" in router_host:
        router_host = f"[{router_host}]"
    listen_host = "0.0.0.0" if hosts else "127.0.0.1"
    _write(d / ROUTER_CONFIG, json.dumps(_router_config(listen_host, usernames), indent=2))
    for role in ROLES:
        _write(d / f"{role}.json5", json.dumps(
            _client_config(usernames[role], passwords[role], router_host, ca_pem), indent=2))
    return d


def _is_ip(h: str) -> bool:
    try:
        ipaddress.ip_address(h)
    except ValueError:
        return False
    return True


# --- CLI --------------------------------------------------------------------------------------
def register(sub: Any) -> None:
    p = sub.add_parser("secure", help="TLS, credentials and access control for a lab network")
    ssub = p.add_subparsers(dest="secure_command", required=True)
    i = ssub.add_parser("init", help="write a lab CA, certificates, credentials and Zenoh "
                                     "configs into DIR (docs/SECURITY.md)")
    i.add_argument("dir", metavar="DIR")
    i.add_argument("--hosts", default="", metavar="H1,H2,...",
                   help="names and addresses the router and the study server are reached by "
                        "(the first is the router's, in the client configs); localhost and "
                        "127.0.0.1 are always added")
    i.add_argument("--force", action="store_true", help="replace the files of an earlier run")
    i.set_defaults(func=run_init)


def run_init(args: argparse.Namespace) -> int:
    hosts = [h.strip() for h in args.hosts.split(",") if h.strip()]
    d = init(args.dir, hosts, force=args.force)
    print(f"[secure] wrote {d}: CA {CA_CERT}, router and HTTPS certificates for "
          f"{', '.join(san_names(hosts))}, credentials for {', '.join(ROLES)}, "
          f"{ROUTER_CONFIG} and one client config per role")
    print(f"[secure] CA SHA-256 fingerprint (check it on each device that installs "
          f"{CA_CERT}): {ca_fingerprint(d / CA_CERT)}")
    print(f"[secure] next: lunaa up --secure {args.dir}   (docs/SECURITY.md)")
    return 0
