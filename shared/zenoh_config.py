"""The one builder of a ``zenoh.Config`` for occdiff's sessions: robots, servers, the router and tests.

Every session is found only through explicit endpoints: a default ``zenoh.Config()`` scouts by UDP
multicast and gossip and listens on every interface, so both scouting modes are always turned off. A
JSON5 file (TLS certificates, access control) may be the base; mode, endpoints and scouting are then set
over it, so no file can turn scouting back on.

Zenoh is imported only when a config is built: ``import occdiff.shared`` never loads it.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from typing import TYPE_CHECKING, Literal

from occdiff.shared.errors import ConfigError

if TYPE_CHECKING:
    import zenoh

__all__ = ["zenoh_config"]

Mode = Literal["client", "peer", "router"]


def zenoh_config(mode: Mode, *, connect: Sequence[str] | None = None, listen: Sequence[str] | None = None,
                 config_file: str | os.PathLike[str] | None = None, field: str = "zenoh_config") -> zenoh.Config:
    """A Zenoh config: ``config_file`` loaded first (a :class:`ConfigError` naming ``field`` when Zenoh
    cannot read it), then ``mode``, the ``connect`` and ``listen`` endpoints given (None leaves the file's
    value; ``[]`` clears it) and multicast and gossip scouting off."""
    import zenoh

    try:
        cfg = zenoh.Config.from_file(str(config_file)) if config_file is not None else zenoh.Config()
    except Exception as exc:  # zenoh raises its own ZError for unreadable or invalid files
        raise ConfigError(f"cannot load the Zenoh config {config_file}: {exc}", field=field) from None
    cfg.insert_json5("mode", json.dumps(mode))
    if connect is not None:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    return cfg
