"""Who may talk to whom on Zenoh: the credentials and access-control files of an occdiff fleet.

A fleet is a router, its servers and its robots (docs/security.md). Every Zenoh link authenticates
with a client certificate from a local CA (mutual TLS), with a user name and password, or with both;
the router's ``access_control`` then pins what each identity may do to the keys of
:mod:`occdiff.shared.keys`:

- robot ``R`` may publish only on ``occdiff/v1/servers/*/requests/R``, subscribe only to
  ``occdiff/v1/predictions/R``, watch the servers' liveliness tokens and query their model keys;
- server ``S`` (pinned to server ids matching its pattern, ``S`` itself by default) may subscribe to
  ``occdiff/v1/servers/S/requests/*``, publish on ``occdiff/v1/predictions/*``, declare its liveliness
  token ``occdiff/v1/servers/S`` and its model queryable;
- everything else is denied, in both directions (``default_permission: deny``).

:func:`fleet_files` builds the JSON documents (pure); :func:`write_fleet` adds the CA and certificates
(made with the ``openssl`` command line) and writes everything to a folder.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import secrets
import shutil
import subprocess
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from occdiff.shared import keys
from occdiff.shared.errors import ConfigError

__all__ = [
    "AUTH_MODES",
    "Auth",
    "FleetSpec",
    "Identity",
    "access_control",
    "fleet_files",
    "issue_certificate",
    "make_ca",
    "write_fleet",
]

Auth = Literal["mtls", "usrpwd", "both"]
AUTH_MODES: tuple[Auth, ...] = ("mtls", "usrpwd", "both")
_P = keys.PREFIX


@dataclass(frozen=True)
class Identity:
    """One credential: ``name`` is the certificate's common name and the user name.

    ``role`` ``robot``: ``name`` is also the robot id its requests must carry. ``role`` ``server``:
    ``server_ids`` is the key chunk its server ids must match (``name`` itself, or ``*`` for replicas
    that take their id from a host name)."""

    name: str
    role: Literal["robot", "server"]
    server_ids: str = ""

    def __post_init__(self) -> None:
        try:
            keys.validate_id(self.name, f"{self.role} name")
        except ValueError as exc:
            raise ConfigError(str(exc), field=self.role) from None
        if self.role == "server" and self.server_ids != "*":
            object.__setattr__(self, "server_ids", self.server_ids or self.name)
            try:
                keys.validate_id(self.server_ids, "server id")
            except ValueError as exc:
                raise ConfigError(str(exc), field="servers") from None


@dataclass(frozen=True)
class FleetSpec:
    """The identities of a fleet and how they authenticate.

    ``hosts``: the names and addresses robots and servers dial the router by (the router certificate's
    subject alternative names); ``days``: validity of the CA and certificates."""

    robots: tuple[Identity, ...]
    servers: tuple[Identity, ...]
    auth: Auth = "mtls"
    hosts: tuple[str, ...] = ("localhost", "127.0.0.1")
    days: int = 365
    passwords: dict[str, str] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        if self.auth not in AUTH_MODES:
            raise ConfigError(f"auth must be one of {', '.join(AUTH_MODES)}, got {self.auth!r}", field="auth")
        if not self.robots:
            raise ConfigError("a fleet needs at least one robot", field="robots")
        if not self.servers:
            raise ConfigError("a fleet needs at least one server", field="servers")
        names = [i.name for i in (*self.robots, *self.servers)]
        dup = sorted({n for n in names if names.count(n) > 1} | ({"router"} & set(names)))
        if dup:
            raise ConfigError(f"identity names must be unique and not 'router', got {', '.join(dup)} twice "
                              f"or reserved", field="robots")
        if not self.hosts:
            raise ConfigError("the router certificate needs at least one host name", field="hosts")
        if not 1 <= self.days <= 36500:
            raise ConfigError(f"days must lie in [1, 36500], got {self.days}", field="days")
        for ident in (*self.robots, *self.servers):
            self.passwords.setdefault(ident.name, secrets.token_urlsafe(24))

    @property
    def identities(self) -> tuple[Identity, ...]:
        return (*self.robots, *self.servers)

    @property
    def tls(self) -> bool:
        return self.auth in ("mtls", "both")

    @property
    def usrpwd(self) -> bool:
        return self.auth in ("usrpwd", "both")


def _rule(rule_id: str, flow: str, messages: Sequence[str], key_exprs: Sequence[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": list(key_exprs)}


def _robot_rules(robot: str) -> list[dict[str, Any]]:
    return [
        _rule(f"{robot}-send", "ingress", ["put"], [f"{_P}/servers/*/requests/{robot}"]),
        # a publisher sends only once it knows of a matching subscriber, so the servers' subscriptions
        # (declared on .../requests/*) must reach the robot
        _rule(f"{robot}-see-takers", "egress", ["declare_subscriber"], [f"{_P}/servers/*/requests/*"]),
        _rule(f"{robot}-listen", "ingress", ["declare_subscriber"], [f"{_P}/predictions/{robot}"]),
        _rule(f"{robot}-hear", "egress", ["put"], [f"{_P}/predictions/{robot}"]),
    ]


# what every robot needs to find servers and read their model description
_DISCOVER = [
    _rule("robots-discover", "ingress", ["declare_liveliness_subscriber", "liveliness_query", "query"],
          [f"{_P}/servers/*", f"{_P}/servers/*/model"]),
    _rule("robots-see-servers", "egress", ["liveliness_token", "reply"], [f"{_P}/servers/*", f"{_P}/servers/*/model"]),
]


def _server_rules(server: Identity) -> list[dict[str, Any]]:
    sid, name = server.server_ids, server.name
    return [
        _rule(f"{name}-take", "ingress", ["declare_subscriber"], [f"{_P}/servers/{sid}/requests/*"]),
        _rule(f"{name}-get", "egress", ["put"], [f"{_P}/servers/{sid}/requests/*"]),
        _rule(f"{name}-answer", "ingress", ["put"], [f"{_P}/predictions/*"]),
        _rule(f"{name}-see-listeners", "egress", ["declare_subscriber"], [f"{_P}/predictions/*"]),
        _rule(f"{name}-announce", "ingress", ["liveliness_token", "declare_queryable", "reply"],
              [f"{_P}/servers/{sid}", f"{_P}/servers/{sid}/model"]),
        _rule(f"{name}-describe", "egress", ["query"], [f"{_P}/servers/{sid}/model"]),
    ]


def access_control(spec: FleetSpec) -> dict[str, Any]:
    """The router's ``access_control`` section: deny by default, each identity its own keys."""
    rules: list[dict[str, Any]] = list(_DISCOVER)
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for ident in spec.identities:
        subject: dict[str, Any] = {"id": ident.name}
        # both fields in one subject: a link must match both (certificate and user name)
        if spec.tls:
            subject["cert_common_names"] = [ident.name]
        if spec.usrpwd:
            subject["usernames"] = [ident.name]
        subjects.append(subject)
        own = _robot_rules(ident.name) if ident.role == "robot" else _server_rules(ident)
        rules += own
        extra = [r["id"] for r in _DISCOVER] if ident.role == "robot" else []
        policies.append({"id": ident.name, "subjects": [ident.name], "rules": [r["id"] for r in own] + extra})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def fleet_files(spec: FleetSpec, where: str) -> dict[str, Any]:
    """Every JSON document of the fleet by file name; paths inside them point into ``where`` (the
    folder as the processes will see it, e.g. a container mount).

    ``router.json5`` for ``occdiff router --config`` (or ``occdiff serve --zenoh-mode router``),
    ``<name>.json5`` for each robot (``occdiff robot/loadtest --zenoh-config``) and server
    (``occdiff serve --zenoh-mode client --zenoh-config``), and with passwords ``credentials.txt``
    (``user:password`` lines, read by the router only; a str)."""
    def path(name: str) -> str:
        return f"{where.rstrip('/')}/{name}"

    router: dict[str, Any] = {"access_control": access_control(spec), "transport": {}}
    if spec.tls:
        router["transport"]["link"] = {
            "protocols": ["tls"],
            "tls": {"listen_certificate": path("router.pem"), "listen_private_key": path("router-key.pem"),
                    "root_ca_certificate": path("ca.pem"), "enable_mtls": True}}
    if spec.usrpwd:
        router["transport"]["auth"] = {"usrpwd": {"dictionary_file": path("credentials.txt")}}
    files: dict[str, Any] = {"router.json5": router}
    for ident in spec.identities:
        cfg: dict[str, Any] = {"transport": {}}
        if spec.tls:
            cfg["transport"]["link"] = {
                "protocols": ["tls"],
                "tls": {"root_ca_certificate": path("ca.pem"), "enable_mtls": True,
                        "connect_certificate": path(f"{ident.name}.pem"),
                        "connect_private_key": path(f"{ident.name}-key.pem")}}
        if spec.usrpwd:
            cfg["transport"]["auth"] = {"usrpwd": {"user": ident.name, "password": spec.passwords[ident.name]}}
        files[f"{ident.name}.json5"] = cfg
    if spec.usrpwd:
        files["credentials.txt"] = "".join(f"{i.name}:{spec.passwords[i.name]}\n" for i in spec.identities)
    return files


# ------------------------------------------------------------------------------------------ certificates

def _openssl(*args: str, cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise ConfigError("the openssl command line is needed to make certificates (apt install openssl)",
                          field="auth")
    done = subprocess.run([exe, *args], cwd=cwd, capture_output=True, text=True, timeout=60, check=False)
    if done.returncode != 0:
        raise ConfigError(f"openssl {args[0]} failed: {done.stderr.strip()[-500:]}", field="auth")


def _private(path: Path) -> None:
    os.chmod(path, 0o600)


def make_ca(folder: Path, *, days: int, name: str = "occdiff fleet CA") -> tuple[Path, Path]:
    """A self-signed CA (EC P-256): ``(ca.pem, ca-key.pem)`` in ``folder``."""
    # absolute: openssl runs in ``folder``, where a relative ``folder`` would name a subfolder of itself
    folder = folder.resolve()
    cert, key = folder / "ca.pem", folder / "ca-key.pem"
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", str(key), "-out", str(cert), "-days", str(days), "-subj", f"/CN={name}",
             "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign",
             cwd=folder)
    _private(key)
    return cert, key


def issue_certificate(folder: Path, name: str, *, ca: tuple[Path, Path], dns: Sequence[str] = (),
                      ips: Sequence[str] = (), not_before: dt.datetime | None = None,
                      not_after: dt.datetime | None = None, days: int = 365) -> tuple[Path, Path]:
    """A certificate with common name ``name`` signed by ``ca`` (``(cert, key)``), usable to serve TLS
    and as a client certificate: ``(name.pem, name-key.pem)`` in ``folder``. ``not_before`` /
    ``not_after`` (UTC) set its validity window (default: now for ``days``)."""
    start = not_before or dt.datetime.now(dt.UTC) - dt.timedelta(minutes=5)
    end = not_after or start + dt.timedelta(days=days)
    folder = folder.resolve()  # absolute: openssl runs in a temporary folder
    cert, key = folder / f"{name}.pem", folder / f"{name}-key.pem"
    sans = [f"DNS:{d}" for d in (name, *dns)] + [f"IP:{ip}" for ip in ips]
    with tempfile.TemporaryDirectory(prefix="occdiff-ca-") as tmp:
        work = Path(tmp)
        (work / "index.txt").write_text("")
        (work / "serial").write_text(secrets.token_hex(16) + "\n")
        (work / "ca.cnf").write_text(
            "[ca]\ndefault_ca = fleet\n[fleet]\ndir = .\ndatabase = ./index.txt\nnew_certs_dir = .\n"
            "serial = ./serial\ndefault_md = sha256\npolicy = any\nunique_subject = no\n"
            "[any]\ncommonName = supplied\n"
            "[leaf]\nbasicConstraints = critical,CA:FALSE\nkeyUsage = critical,digitalSignature,keyEncipherment\n"
            f"extendedKeyUsage = serverAuth,clientAuth\nsubjectAltName = {','.join(sans)}\n")
        _openssl("req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
                 "-keyout", str(key), "-out", "leaf.csr", "-subj", f"/CN={name}", cwd=work)
        _private(key)
        stamp = "%Y%m%d%H%M%SZ"
        _openssl("ca", "-batch", "-config", "ca.cnf", "-extensions", "leaf", "-notext",
                 "-cert", str(ca[0].resolve()), "-keyfile", str(ca[1].resolve()), "-in", "leaf.csr",
                 "-out", str(cert.resolve()), "-startdate", start.strftime(stamp), "-enddate", end.strftime(stamp),
                 cwd=work)
    return cert, key


def write_fleet(spec: FleetSpec, out: Path, *, where: str | None = None) -> dict[str, Path]:
    """Write the fleet's files into ``out`` (created; existing files are refused, never overwritten):
    the CA and one certificate per identity plus the router's (mTLS), the credentials (passwords), the
    Zenoh configs of :func:`fleet_files`. ``where``: the folder as the processes will see it
    (default: ``out``, absolute). Returns the written paths by name; private keys and the credential
    files are readable by their owner only."""
    out.mkdir(parents=True, exist_ok=True)
    documents = fleet_files(spec, where or str(out.resolve()))
    names = list(documents)
    if spec.tls:
        names += ["ca.pem", "ca-key.pem", "router.pem", "router-key.pem"]
        names += [n for i in spec.identities for n in (f"{i.name}.pem", f"{i.name}-key.pem")]
    clash = sorted(n for n in names if (out / n).exists())
    if clash:
        raise ConfigError(f"{out} already holds {', '.join(clash[:4])}{' ...' if len(clash) > 4 else ''}; "
                          f"choose an empty folder (a fleet's CA is made once)", field="out")
    written: dict[str, Path] = {}
    if spec.tls:
        ca = make_ca(out, days=spec.days)
        written.update({"ca.pem": ca[0], "ca-key.pem": ca[1]})
        dns = [h for h in spec.hosts if not _is_ip(h)]
        ips = [h for h in spec.hosts if _is_ip(h)]
        cert, key = issue_certificate(out, "router", ca=ca, dns=dns, ips=ips, days=spec.days)
        written.update({"router.pem": cert, "router-key.pem": key})
        for ident in spec.identities:
            cert, key = issue_certificate(out, ident.name, ca=ca, days=spec.days)
            written.update({cert.name: cert, key.name: key})
    for name, doc in documents.items():
        path = out / name
        path.write_text(doc if isinstance(doc, str) else json.dumps(doc, indent=2) + "\n")
        if name == "credentials.txt" or (spec.usrpwd and name != "router.json5"):
            _private(path)  # passwords inside
        written[name] = path
    return written


def _is_ip(host: str) -> bool:
    import ipaddress

    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True
