"""compose.yaml as the tests read it: loading, Compose variable interpolation, which services a set of
profiles starts, turning a service's ``command`` + ``environment`` into a loopback process (hosts and
ports rewritten), and the ``occdiff security init`` line the secure profiles are documented with.

The loopback integration test must run *the same* commands and environment the containers run, so it
takes them from here rather than restating them.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from occdiff.testing import free_port

__all__ = [
    "ROOT",
    "SECURITY_MOUNT",
    "compose_schema",
    "documented_security_init",
    "free_port",
    "interpolate",
    "load_compose",
    "service_process",
    "started_services",
]

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = ROOT / "compose.yaml"
DEPLOYMENT_DOC = ROOT / "docs" / "deployment.md"
# where the secure services see the folder of `occdiff security init` (its --paths-as)
SECURITY_MOUNT = "/etc/occdiff/zenoh"

# ${VAR}, ${VAR:-default}, ${VAR-default}, ${VAR:?message}, ${VAR?message}, $VAR and the $$ escape
_VAR = re.compile(r"\$(?:(?P<escaped>\$)|\{(?P<braced>[A-Za-z_][A-Za-z0-9_]*)(?P<op>:?[-?])?(?P<arg>[^}]*)\}"
                  r"|(?P<bare>[A-Za-z_][A-Za-z0-9_]*))")


def compose_schema() -> dict[str, Any]:
    """The Compose Specification JSON schema vendored by check-jsonschema."""
    text = (resources.files("check_jsonschema.builtin_schemas.vendor") / "compose-spec.json").read_text()
    return json.loads(text)


def load_compose(path: Path = COMPOSE) -> dict[str, Any]:
    """compose.yaml as YAML (anchors and ``<<`` merges resolved), before interpolation."""
    return yaml.safe_load(path.read_text())


def interpolate(value: Any, env: Mapping[str, str]) -> Any:
    """Compose-style interpolation of every string in ``value`` from ``env``."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def sub(m: re.Match[str]) -> str:
        if m["escaped"]:
            return "$"
        name = m["braced"] or m["bare"]
        op, arg = m["op"], m["arg"] or ""
        if m["braced"] and not op and arg:
            raise ValueError(f"unsupported interpolation {m[0]!r}")
        current = env.get(name)
        unset = current is None or (op is not None and op.startswith(":") and current == "")
        if op in (":-", "-") and unset:
            return arg
        if op in (":?", "?") and unset:
            raise ValueError(f"{name} is required: {arg}")
        return current or ""

    return _VAR.sub(sub, value)


def started_services(compose: Mapping[str, Any], profiles: list[str]) -> set[str]:
    """The services ``docker compose --profile P ... up`` starts: those without ``profiles`` and those
    naming one of ``profiles``."""
    return {name for name, svc in compose["services"].items()
            if not svc.get("profiles") or set(svc["profiles"]) & set(profiles)}


def documented_security_init(doc: Path = DEPLOYMENT_DOC) -> list[str]:
    """The ``occdiff security init ...`` command of docs/deployment.md, as argv (``occdiff`` first).

    The first line of the document that starts with it; a ``\\`` continuation joins the next line."""
    lines = doc.read_text().splitlines()
    for i, line in enumerate(lines):
        if line.strip().startswith("occdiff security init "):
            text = line.strip()
            while text.endswith("\\"):
                i += 1
                text = text[:-1] + " " + lines[i].strip()
            return text.split("#", 1)[0].split()
    raise AssertionError(f"{doc} shows no `occdiff security init` command")


def service_process(compose: Mapping[str, Any], service: str, *, rewrite: Mapping[str, str],
                    extra_env: Mapping[str, str] | None = None,
                    host_env: Mapping[str, str] | None = None) -> tuple[list[str], dict[str, str]]:
    """The ``occdiff`` arguments and ``OCCDIFF_*`` environment of ``service`` for a loopback run.

    ``rewrite`` maps substrings (container host names, bind addresses, in-image paths) to their
    loopback values and is applied to every argument and environment value; ``extra_env`` is added
    last (what differs per replica, such as the server id). Compose variables are interpolated from
    ``host_env`` (default: none set, so compose.yaml's own defaults apply).
    """
    spec = interpolate(compose["services"][service], host_env or {})
    command = spec.get("command")
    if isinstance(command, str):
        command = command.split()
    environment = spec.get("environment") or {}
    if isinstance(environment, list):
        environment = dict(item.split("=", 1) for item in environment)

    def apply(text: str) -> str:
        for old, new in rewrite.items():
            text = text.replace(old, new)
        return text

    args = [apply(str(a)) for a in command]
    env = {k: apply("" if v is None else str(v)) for k, v in environment.items()}
    env.update(extra_env or {})
    return args, env
