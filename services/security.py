"""Authenticated Zenoh sessions with access control: identities, credentials, the ACL.

Every process of a system has an *identity*: one per service (``bench``,
``fastloop``, ``telemetry`` — the fast loop's telemetry publisher —,
``windid``, ``recorder``), ``operator`` and ``observer`` for people and their
tools, and ``router`` for a Zenoh router. With ``zenoh.auth = "on"`` (the
default) each Zenoh session:

* links only over mutually authenticated TLS (``tls/`` endpoints; a ``tcp/``
  endpoint is taken as ``tls/`` on the same address): every certificate is
  signed by the system's own CA and carries the identity as its common name,
  so *both* ends of every link know who is on the other side;
* also authenticates with Zenoh's user/password extension
  (``transport/auth/usrpwd``): a listener admits only users of the system's
  dictionary file;
* applies the same access-control list (:func:`acl_config`) on every link,
  keyed on the remote's certificate common name, default deny.

Why TLS on loopback too: Zenoh's user/password check is one-way — the side
that accepts a link learns the dialer's user name, the dialer learns nothing
about whom it reached. In the peer network every process both dials (peers
found by gossip) and accepts, so with user names alone the dialing side of a
link has no subject to apply rules to: with ``default_permission: deny`` the
network does not link at all, and any rule loose enough to let it link also
admits whatever a dialed stranger sends. Certificate common names exist on
both ends (measured: docs/SECURITY.md).

A credentials *set* is a directory (written by :func:`write_credentials`,
``pfc up`` and ``pfc credentials``): ``users.txt`` (``user:password`` lines,
the dictionary every listener needs), ``ca.pem``, and one ``<identity>.json``
per identity (user, password, CA, certificate and private key), all files
mode 0600 in a 0700 directory. The CA's private key is not kept: nobody can
mint a new identity for a running system. A client needs only its own
``<identity>.json`` (``--credentials FILE`` or ``PFC_CREDENTIALS``).
"""

from __future__ import annotations

import base64
import datetime
import ipaddress
import json
import os
import secrets
import stat
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "SERVICE_IDENTITIES",
    "CLIENT_ROLES",
    "IDENTITIES",
    "SecurityError",
    "Identity",
    "identity_for",
    "acl_config",
    "write_credentials",
    "load_identity",
    "session_security",
    "router_security",
    "ENV_CREDENTIALS",
]

#: identities of the processes of a system (one each)
SERVICE_IDENTITIES = ("bench", "fastloop", "telemetry", "windid", "recorder")
#: identities handed to people and their tools
CLIENT_ROLES = ("operator", "observer")
#: every identity a credentials set holds
IDENTITIES = SERVICE_IDENTITIES + CLIENT_ROLES + ("router",)
#: environment variable naming a client's credentials file
ENV_CREDENTIALS = "PFC_CREDENTIALS"

#: Zenoh session name (transport.open_session's ``service``) -> identity; any other name is a
#: client and takes its identity from its credentials file
_SESSION_IDENTITY = {
    "bench": "bench",
    "fastloop": "fastloop",
    "fastloop-telemetry": "telemetry",
    "windid": "windid",
    "recorder": "recorder",
    # `pfc up` watches: telemetry, acknowledgements, status, liveliness, nothing else
    "up": "observer",
}

_DICTIONARY = "users.txt"
_CA = "ca.pem"
_CERT_DAYS = 825


class SecurityError(ValueError):
    """Credentials that cannot be used (missing, readable by others, unknown identity, malformed)."""


# --------------------------------------------------------------------------- the ACL
_L = "pfc/*"  # every loop: the rules do not depend on the loop name, so one file serves any system
_ALL_MESSAGES = [
    "put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
    "liveliness_token", "liveliness_query", "declare_liveliness_subscriber",
]


def _rule(rid: str, messages: list[str], keys: list[str], flows: tuple[str, ...] = ("ingress",)) -> dict:
    return {"id": rid, "permission": "allow", "flows": list(flows), "messages": messages, "key_exprs": keys}


def _serves(name: str, queryables: Iterable[str] = ()) -> list[str]:
    """Key expressions a process declares queryables on and replies from: its status and control keys."""
    return [f"{_L}/status/{name}", *(f"{_L}/control/{q}" for q in queryables)]


def _rules() -> dict[str, dict]:
    """Every rule of the ACL by id. Ingress rules say what a remote may *send* us; the one egress
    rule lets everything leave, because Zenoh pushes a put only to a remote whose subscriber
    declaration was admitted, so the ingress rules on declarations decide who receives what."""
    # services.wire.TELEMETRY_STREAMS and POL_SLOPES_STREAM
    telemetry_streams = ("residual", "pol", "commands", "timing", "state", "pol_slopes")
    r = [
        _rule("egress", _ALL_MESSAGES, ["pfc/**"], ("egress",)),
        # everybody may watch liveliness and ask for status
        _rule("watch", ["liveliness_query", "declare_liveliness_subscriber", "query"],
              [f"{_L}/alive/**", f"{_L}/status/**"]),
        _rule("read-telemetry", ["declare_subscriber"], [f"{_L}/telemetry/**", f"{_L}/control/coefficients/ack"]),
        # a router forwards for its clients; it checks them on its own ingress with these same rules
        _rule("router", _ALL_MESSAGES, ["pfc/**"]),
        # the frame path
        _rule("bench", ["put"], [f"{_L}/wfs/slopes", f"{_L}/telemetry/bench"]),
        _rule("bench-read", ["declare_subscriber"], [f"{_L}/dm/commands"]),
        _rule("fastloop", ["put"], [f"{_L}/dm/commands", f"{_L}/control/coefficients/ack", f"{_L}/telemetry/watchdog"]),
        _rule("fastloop-read", ["declare_subscriber"], [f"{_L}/wfs/slopes", f"{_L}/control/coefficients"]),
        _rule("telemetry", ["put"], [f"{_L}/telemetry/{s}" for s in telemetry_streams]),
        # the slow services
        _rule("windid", ["put"], [f"{_L}/control/coefficients", f"{_L}/telemetry/windid"]),
        _rule("recorder-read", ["declare_subscriber"],
              [f"{_L}/wfs/slopes", f"{_L}/dm/commands", f"{_L}/control/coefficients"]),
        # people
        _rule("operate", ["query"], [f"{_L}/control/**"]),
        _rule("operator-put", ["put"], [f"{_L}/control/coefficients"]),
        # the dashboard's own presence (pfc view runs as operator or observer)
        _rule("view-presence", ["liveliness_token"], [f"{_L}/alive/view"]),
        _rule("view-serve", ["declare_queryable", "reply"], _serves("view")),
    ]
    controls = {"fastloop": ("controller", "gain", "leak", "loop", "auto", "calibrate"), "windid": ("identify",),
                "recorder": ("record",), "bench": ()}
    for name, queryables in controls.items():
        # alive/<service> and status/<service> come only from that service
        r.append(_rule(f"{name}-presence", ["liveliness_token"], [f"{_L}/alive/{name}"]))
        r.append(_rule(f"{name}-serve", ["declare_queryable", "reply"], _serves(name, queryables)))
    return {x["id"]: x for x in r}


#: identity -> the ids of its rules (besides "egress" and "watch", which everybody has)
ROLE_RULES: dict[str, tuple[str, ...]] = {
    "bench": ("bench", "bench-read", "bench-presence", "bench-serve"),
    "fastloop": ("fastloop", "fastloop-read", "fastloop-presence", "fastloop-serve"),
    "telemetry": ("telemetry",),  # the publisher child has no token and no status of its own
    "windid": ("windid", "read-telemetry", "windid-presence", "windid-serve"),
    "recorder": ("recorder-read", "read-telemetry", "recorder-presence", "recorder-serve"),
    "operator": ("operate", "operator-put", "read-telemetry", "view-presence", "view-serve"),
    "observer": ("read-telemetry", "view-presence", "view-serve"),
    "router": ("router",),
}


def acl_config() -> dict:
    """The ``access_control`` block every session and router of a system applies.

    Subjects are certificate common names (known on both ends of a TLS link,
    unlike user names). Default deny: a message type or key not listed for a
    remote's identity is dropped where it arrives, at the first hop.
    """
    rules = _rules()
    subjects = [{"id": ident, "cert_common_names": [ident]} for ident in ROLE_RULES]
    policies = [{"id": f"{ident}-policy", "subjects": [ident], "rules": ["egress", "watch", *ids]}
                for ident, ids in ROLE_RULES.items()]
    used = {i for p in policies for i in p["rules"]}
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": [rules[i] for i in rules if i in used],
        "subjects": subjects,
        "policies": policies,
    }


# --------------------------------------------------------------------------- credential files
@dataclass(frozen=True)
class Identity:
    """One identity's credentials, as read from its ``<identity>.json`` file."""

    user: str
    password: str
    ca_pem: str
    cert_pem: str
    key_pem: str
    path: Path


def _check_private(path: Path) -> None:
    try:
        st = path.stat()
    except FileNotFoundError:
        raise SecurityError(f"credentials file {path} does not exist") from None
    if st.st_mode & 0o077:
        raise SecurityError(
            f"credentials file {path} is readable by other users (mode {stat.S_IMODE(st.st_mode):o}); "
            f"run: chmod 600 {path}"
        )


def load_identity(path: str | Path, expect: str | None = None) -> Identity:
    """Read and check an identity file (mode 0600, known identity, complete).

    Parameters
    ----------
    path : str or Path
        The ``<identity>.json`` file.
    expect : str, optional
        The identity the caller must be (a service's own); another one is an error.
    """
    p = Path(path).expanduser()
    _check_private(p)
    try:
        data = json.loads(p.read_text())
        ident = Identity(user=data["user"], password=data["password"], ca_pem=data["ca_pem"],
                         cert_pem=data["cert_pem"], key_pem=data["key_pem"], path=p.resolve())
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise SecurityError(f"credentials file {p} is not a PFC identity file ({type(exc).__name__}: {exc})") from None
    if ident.user not in IDENTITIES:
        raise SecurityError(f"credentials file {p}: unknown identity {ident.user!r}, expected one of {IDENTITIES}")
    if expect is not None and ident.user != expect:
        raise SecurityError(f"credentials file {p} is for {ident.user!r}, this process is {expect!r}")
    return ident


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)  # an existing file keeps its mode through O_CREAT


def write_credentials(directory: str | Path, hosts: Iterable[str] = (), *, overwrite: bool = False) -> Path:
    """Generate a credentials set: a CA, one certificate and password per identity, the dictionary.

    Parameters
    ----------
    directory : str or Path
        Created with mode 0700 (it must not exist, or be empty, unless ``overwrite``).
    hosts : iterable of str
        Extra host names or IP addresses the certificates are valid for (a router's
        ``router`` or ``rtc1.example.org``); ``localhost``, ``127.0.0.1`` and ``::1``
        are always included.
    overwrite : bool
        Replace the files of an existing set (every running process must get the new ones).

    Returns
    -------
    Path
        The directory.
    """
    try:
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID
    except ImportError:  # pragma: no cover - a declared dependency
        raise SecurityError("generating credentials needs the 'cryptography' package (pip install cryptography)") from None

    d = Path(directory).expanduser()
    if d.exists() and any(d.iterdir()) and not overwrite:
        raise SecurityError(f"{d} is not empty; give a new directory (or overwrite=True / --force)")
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)

    now = datetime.datetime.now(datetime.timezone.utc)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=_CERT_DAYS)

    def name(cn: str):
        return x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn)])

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = (x509.CertificateBuilder().subject_name(name("pfc-ca")).issuer_name(name("pfc-ca"))
          .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
          .not_valid_before(start).not_valid_after(end)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                       data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                       crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    ca_pem = ca.public_bytes(serialization.Encoding.PEM).decode()
    (d / _CA).write_text(ca_pem)

    sans: list = []
    for h in ("localhost", "127.0.0.1", "::1", *hosts):
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            sans.append(x509.DNSName(h))
    users = []
    for ident in IDENTITIES:
        key = ec.generate_private_key(ec.SECP256R1())
        # every process listens (peer mode), so every certificate is a server's and a client's
        cert = (x509.CertificateBuilder().subject_name(name(ident)).issuer_name(ca.subject)
                .public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(start).not_valid_after(end)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.SubjectAlternativeName(sans), critical=False)
                .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH,
                                                      x509.oid.ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .sign(ca_key, hashes.SHA256()))
        password = secrets.token_urlsafe(24)
        users.append(f"{ident}:{password}")
        _write_private(d / f"{ident}.json", json.dumps({
            "user": ident,
            "password": password,
            "ca_pem": ca_pem,
            "cert_pem": cert.public_bytes(serialization.Encoding.PEM).decode(),
            "key_pem": key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                         serialization.NoEncryption()).decode(),
        }, indent=1) + "\n")
        # the router's files also as plain PEM files, for zenohd's configuration (configs/zenoh-router.json5)
        if ident == "router":
            _write_private(d / "router.key", json.loads((d / "router.json").read_text())["key_pem"])
            (d / "router.pem").write_text(cert.public_bytes(serialization.Encoding.PEM).decode())
    _write_private(d / _DICTIONARY, "\n".join(users) + "\n")
    return d


# --------------------------------------------------------------------------- zenoh configuration
def identity_for(service: str) -> str | None:
    """The identity a session named ``service`` runs as, or None for a client (its credentials file decides)."""
    return _SESSION_IDENTITY.get(service)


def _b64(pem: str) -> str:
    return base64.b64encode(pem.encode()).decode()


def _tls_block(ident: Identity) -> dict:
    return {
        "root_ca_certificate_base64": _b64(ident.ca_pem),
        "listen_certificate_base64": _b64(ident.cert_pem),
        "listen_private_key_base64": _b64(ident.key_pem),
        "connect_certificate_base64": _b64(ident.cert_pem),
        "connect_private_key_base64": _b64(ident.key_pem),
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }


def session_security(
    service: str, credentials_dir: str | None, credentials: str | None, *, listens: bool
) -> tuple[dict[str, object], Identity]:
    """The Zenoh configuration entries (path -> JSON value) that secure one session.

    Parameters
    ----------
    service : str
        The session's name (``bench``, ``fastloop``, ``cli``, ``view``...): a service runs as
        its own identity from ``credentials_dir``; any other name is a client and runs as the
        identity of ``credentials`` (else ``credentials_dir``'s ``operator.json``).
    credentials_dir, credentials : str or None
        ``zenoh.credentials_dir`` / ``zenoh.credentials``.
    listens : bool
        Whether the session listens: it then needs the dictionary (``users.txt``) of
        ``credentials_dir`` to admit anyone.

    Raises
    ------
    SecurityError
        No credentials, a file missing or readable by others, an identity that is not this
        process's.
    """
    own = identity_for(service)
    if own is not None and credentials_dir:
        ident = load_identity(Path(credentials_dir).expanduser() / f"{own}.json", expect=own)
    elif credentials:
        ident = load_identity(credentials, expect=own)
    elif credentials_dir:
        ident = load_identity(Path(credentials_dir).expanduser() / "operator.json")
    else:
        raise SecurityError(
            f"{service}: zenoh.auth is \"on\" but no credentials were given: pass --credentials FILE or set "
            f"{ENV_CREDENTIALS}=FILE (the <identity>.json `pfc up` prints), or zenoh.credentials_dir for a "
            "service; zenoh.auth = \"off\" runs unauthenticated"
        )
    usrpwd: dict[str, object] = {"user": ident.user, "password": ident.password}
    if listens:
        if not credentials_dir:
            raise SecurityError(f"{service}: a listening session needs zenoh.credentials_dir (its {_DICTIONARY})")
        dictionary = Path(credentials_dir).expanduser() / _DICTIONARY
        _check_private(dictionary)
        usrpwd["dictionary_file"] = str(dictionary.resolve())
    entries = {
        "transport/auth/usrpwd": usrpwd,
        "transport/link/tls": _tls_block(ident),
        "access_control": acl_config(),
    }
    return entries, ident


def router_security(credentials_dir: str | Path) -> dict[str, object]:
    """The configuration entries of a router (``pfc router``) from a credentials set."""
    d = Path(credentials_dir).expanduser()
    ident = load_identity(d / "router.json", expect="router")
    dictionary = d / _DICTIONARY
    _check_private(dictionary)
    return {
        "transport/auth/usrpwd": {"dictionary_file": str(dictionary.resolve())},
        "transport/link/tls": _tls_block(ident),
        "access_control": acl_config(),
    }


def secure_endpoint(endpoint: str) -> str:
    """``tcp/HOST:PORT`` -> ``tls/HOST:PORT``; any other endpoint unchanged."""
    return "tls/" + endpoint[4:] if endpoint.startswith("tcp/") else endpoint
