"""``occdiff router``: a standalone Zenoh router for a deployment with several servers and robots.

The Python binding opens a session in ``router`` mode, which routes for every ``client`` session
connected to it, so no separate ``zenohd`` is needed. Servers
(``occdiff serve --zenoh-mode client``) and robots connect to this router; the router itself holds no
occdiff state, so servers can come and go behind it.

Multicast and gossip scouting are always off: peers are found only through the explicit endpoints.
Settings come from flags, then ``OCCDIFF_ROUTER_LISTEN`` (comma-separated endpoints) and
``OCCDIFF_ZENOH_CONFIG`` (a Zenoh JSON5 file, e.g. for TLS and access control: ``occdiff security init``
writes one, docs/security.md), built once in
:func:`settings_from`. The router runs until SIGTERM or SIGINT (or ``--duration`` seconds), then
closes its session.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from occdiff.shared.errors import ConfigError, TransportError

__all__ = ["DEFAULT_LISTEN", "RouterSettings", "add_arguments", "router_config", "run", "settings_from"]

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class RouterSettings:
    """What the router listens on and which base Zenoh config it starts from.

    ``listen``: Zenoh endpoints such as ``tcp/0.0.0.0:7447`` or ``tls/0.0.0.0:7447``;
    ``config_file``: an optional Zenoh JSON5 config applied first (our settings override its
    ``mode``, ``listen/endpoints`` and scouting); ``duration_s``: stop after this many seconds
    (None: run until a signal).
    """

    listen: tuple[str, ...] = (DEFAULT_LISTEN,)
    config_file: Path | None = None
    duration_s: float | None = None

    def __post_init__(self) -> None:
        if not self.listen:
            raise ConfigError("the router needs at least one listen endpoint", field="listen")
        for endpoint in self.listen:
            proto, sep, addr = endpoint.partition("/")
            if not sep or not proto or not addr:
                raise ConfigError(f"listen endpoint {endpoint!r} is not PROTOCOL/ADDRESS, "
                                     f"e.g. tcp/0.0.0.0:7447", field="listen")
        if self.config_file is not None and not self.config_file.is_file():
            raise ConfigError(f"Zenoh config file {str(self.config_file)!r} does not exist",
                                 field="config")
        if self.duration_s is not None and not self.duration_s > 0:
            raise ConfigError(f"duration must be > 0 seconds, got {self.duration_s}", field="duration")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--listen", action="append", metavar="ENDPOINT",
                        help=f"Zenoh endpoint to listen on, repeatable (env OCCDIFF_ROUTER_LISTEN, "
                             f"comma-separated; default {DEFAULT_LISTEN}; tcp/0.0.0.0:7447 for a network)")
    parser.add_argument("--config", type=Path, metavar="FILE",
                        help="Zenoh JSON5 config to start from, e.g. TLS certificates and access control "
                             "(env OCCDIFF_ZENOH_CONFIG)")
    parser.add_argument("--duration", type=float, metavar="S",
                        help="stop after S seconds (default: run until SIGTERM or Ctrl-C)")


def settings_from(args: argparse.Namespace, environ: Mapping[str, str]) -> RouterSettings:
    """Flags first, then ``OCCDIFF_*`` variables, then defaults."""
    listen: list[str] | None = args.listen
    if not listen and environ.get("OCCDIFF_ROUTER_LISTEN"):
        listen = [e.strip() for e in environ["OCCDIFF_ROUTER_LISTEN"].split(",") if e.strip()]
    config = args.config
    if config is None and environ.get("OCCDIFF_ZENOH_CONFIG"):
        config = Path(environ["OCCDIFF_ZENOH_CONFIG"])
    return RouterSettings(listen=tuple(listen or (DEFAULT_LISTEN,)), config_file=config,
                          duration_s=args.duration)


def router_config(settings: RouterSettings) -> Any:
    """The ``zenoh.Config`` of a router session: base file, then mode, endpoints, scouting off."""
    from occdiff.shared.zenoh_config import zenoh_config

    # found only through explicit endpoints: no UDP multicast on the robots' Wi-Fi, no gossip
    return zenoh_config("router", listen=settings.listen, config_file=settings.config_file, field="config")


def run(args: argparse.Namespace) -> int:
    import zenoh

    settings = settings_from(args, os.environ)
    config = router_config(settings)
    stop = threading.Event()

    def _stop(signum: int, _frame: object) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, _stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        try:
            session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise TransportError(f"could not open the Zenoh router on {', '.join(settings.listen)}: {exc}",
                                 field="listen") from None
        with session:
            print(f"occdiff router: zid {session.info.zid()} listening on {', '.join(settings.listen)}",
                  flush=True)
            stop.wait(settings.duration_s)
        print("occdiff router: stopped", file=sys.stderr, flush=True)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
