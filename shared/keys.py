"""Zenoh key expressions of occdiff, built in one place (all under ``occdiff/v1/``).

- ``occdiff/v1/servers/{server_id}``: a liveliness token per live server.
- ``occdiff/v1/servers/{server_id}/requests/{robot_id}``: robots publish requests to the server they chose.
- ``occdiff/v1/predictions/{robot_id}``: servers publish every result and error for that robot, each
  with the server's id as its Zenoh attachment (:func:`origin_attachment`), so a robot can drop a reply
  from a server it did not ask.
- ``occdiff/v1/servers/{server_id}/model``: a server's queryable answering its model description (JSON, as
  ``GET /v1/model``).
"""

from __future__ import annotations

import re

from occdiff.shared.errors import ConfigError

__all__ = [
    "ID_CHARS",
    "MAX_ID_LENGTH",
    "MODEL_SUFFIX",
    "PREFIX",
    "SERVERS_WILDCARD",
    "predictions_key",
    "requests_key",
    "requests_wildcard",
    "model_key",
    "server_id_from_token",
    "origin_attachment",
    "origin_from_attachment",
    "server_token_key",
    "validate_id",
]

PREFIX = "occdiff/v1"
SERVERS_WILDCARD = f"{PREFIX}/servers/*"
#: the characters of an id (robot, server, model, request): never a key-expression separator or wildcard
ID_CHARS = r"A-Za-z0-9_.\-"
MAX_ID_LENGTH = 128
_ID_RE = re.compile(rf"^[{ID_CHARS}]{{1,{MAX_ID_LENGTH}}}$")


def validate_id(value: str, what: str = "id") -> str:
    """An id usable as one key-expression chunk (no ``/``, ``*``, ``$``, ``?`` or ``#``); a
    :class:`~occdiff.shared.errors.ConfigError` naming ``what`` when it is not one."""
    if not isinstance(value, str) or not _ID_RE.match(value):
        raise ConfigError(f"{what} must be 1-{MAX_ID_LENGTH} characters of [A-Za-z0-9_.-], got {value!r}", field=what)
    return value


def server_token_key(server_id: str) -> str:
    return f"{PREFIX}/servers/{validate_id(server_id, 'server_id')}"


MODEL_SUFFIX = "model"


def model_key(server_id: str) -> str:
    """Key of a server's model-description queryable."""
    return f"{server_token_key(server_id)}/{MODEL_SUFFIX}"


def requests_key(server_id: str, robot_id: str) -> str:
    return f"{PREFIX}/servers/{validate_id(server_id, 'server_id')}/requests/{validate_id(robot_id, 'robot_id')}"


def requests_wildcard(server_id: str) -> str:
    return f"{PREFIX}/servers/{validate_id(server_id, 'server_id')}/requests/*"


def predictions_key(robot_id: str) -> str:
    return f"{PREFIX}/predictions/{validate_id(robot_id, 'robot_id')}"


def server_id_from_token(key: str) -> str | None:
    """The server id of a liveliness token key, or None when ``key`` is not one."""
    parts = str(key).split("/")
    if len(parts) == 4 and "/".join(parts[:3]) == f"{PREFIX}/servers":
        return parts[3]
    return None


def origin_attachment(server_id: str) -> bytes:
    """The attachment a server puts on each reply: its server id, UTF-8."""
    return validate_id(server_id, "server_id").encode()


def origin_from_attachment(raw: bytes | None) -> str | None:
    """The server id a reply's attachment names, or None when it names none (or not a valid id)."""
    if not raw:
        return None
    try:
        return validate_id(raw.decode(), "server_id")
    except (UnicodeDecodeError, ValueError):
        return None
