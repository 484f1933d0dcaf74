"""``occdiff security init``: the credentials and access-control files of a fleet, in one folder.

    occdiff security init --robots 4 --out security
    occdiff router --listen tls/0.0.0.0:7447 --config security/router.json5
    occdiff serve --zenoh tls/ROUTER:7447 --zenoh-mode client --zenoh-config security/server.json5 ...
    occdiff robot --robot-id robot-1 --server tls/ROUTER:7447 --zenoh-config security/robot-1.json5 ...

What the files allow is in :mod:`occdiff.security` and docs/security.md.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from occdiff.shared.errors import ConfigError

__all__ = ["add_arguments", "parse_servers", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="security_command", metavar="ACTION", required=True)
    init = sub.add_parser("init", help="make a local CA, certificates, passwords and the Zenoh configs of a fleet",
                          description="Write a fleet's Zenoh credentials and the router's access control into "
                                      "one new folder (docs/security.md).")
    names = init.add_mutually_exclusive_group(required=True)
    names.add_argument("--robots", type=int, metavar="N", help="robots robot-1 ... robot-N")
    names.add_argument("--robot-ids", metavar="ID,ID", help="robot ids, comma-separated")
    init.add_argument("--servers", default="server=*", metavar="NAME[=IDS],...",
                      help="server credentials, comma-separated; NAME=* may serve under any server id "
                           "(replicas named by host), NAME alone only as server id NAME (default server=*)")
    init.add_argument("--auth", choices=("mtls", "usrpwd", "both"), default="mtls",
                      help="client certificates over tls/ endpoints, user/password (any link), or both "
                           "(default mtls)")
    init.add_argument("--hosts", default="localhost,127.0.0.1", metavar="NAME,...",
                      help="names and addresses the router is dialled by, for its certificate "
                           "(default localhost,127.0.0.1; add the workstation's name, and router for compose)")
    init.add_argument("--days", type=int, default=365, help="validity of the CA and certificates (default 365)")
    init.add_argument("--out", type=Path, required=True, metavar="DIR", help="new folder for the files")
    init.add_argument("--paths-as", metavar="DIR",
                      help="the folder as the processes see it, written into the configs (e.g. a container "
                           "mount such as /etc/occdiff/zenoh; default: DIR, absolute)")


def parse_servers(text: str) -> list[tuple[str, str]]:
    """``"a,b=*"`` -> ``[("a", "a"), ("b", "*")]``."""
    out = []
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        name, _, ids = item.partition("=")
        out.append((name.strip(), ids.strip() or name.strip()))
    if not out:
        raise ConfigError("--servers needs at least one name", field="servers")
    return out


def run(args: argparse.Namespace) -> int:
    from occdiff.security import FleetSpec, Identity, write_fleet

    if args.robots is not None:
        if not 1 <= args.robots <= 10000:
            raise ConfigError(f"--robots must lie in [1, 10000], got {args.robots}", field="robots")
        robot_ids = [f"robot-{i}" for i in range(1, args.robots + 1)]
    else:
        robot_ids = [r.strip() for r in args.robot_ids.split(",") if r.strip()]
    spec = FleetSpec(
        robots=tuple(Identity(r, "robot") for r in robot_ids),
        servers=tuple(Identity(n, "server", ids) for n, ids in parse_servers(args.servers)),
        auth=args.auth, hosts=tuple(h.strip() for h in args.hosts.split(",") if h.strip()), days=args.days)
    written = write_fleet(spec, args.out, where=args.paths_as)
    scheme = "tls" if spec.tls else "tcp"
    print(f"occdiff security: {len(written)} files in {args.out} ({spec.auth}; "
          f"{len(spec.robots)} robots, {len(spec.servers)} server credential(s))")
    print(f"  router:  occdiff router --listen {scheme}/0.0.0.0:7447 --config {args.out}/router.json5")
    for s in spec.servers:
        print(f"  server:  occdiff serve --zenoh {scheme}/ROUTER:7447 --zenoh-mode client "
              f"--zenoh-config {args.out}/{s.name}.json5")
    r = spec.robots[0].name
    print(f"  robot:   occdiff robot --robot-id {r} --server {scheme}/ROUTER:7447 --zenoh-config {args.out}/{r}.json5")
    if spec.tls:
        print(f"  keep {args.out}/ca-key.pem away from the robots: it signs new identities")
    return 0
