"""The live 3D view of a robot loop (``--view`` on ``occdiff robot``, ``occdiff ros`` and ``occdiff demo``),
drawn by the rerun viewer (the ``rerun-sdk`` package: ``pip install "occdiff[view]"``).

``--view`` takes one of:

- ``rerun[:PORT]``: start the rerun viewer on this machine (it needs a display), listening on
  127.0.0.1:PORT (default 9876), and stream to it; a viewer already listening there is used instead
  of a new one;
- ``rerun+save:PATH.rrd``: write the recording to ``PATH.rrd`` (no display needed); ``rerun PATH.rrd``
  opens it afterwards;
- ``rerun+serve[:WEB_PORT[:GRPC_PORT]]``: serve it for a browser (web viewer on ``WEB_PORT``, default
  9090; its data on ``GRPC_PORT``, default 9876), both bound to 127.0.0.1 only: from a workstation,
  forward both ports over SSH and open the printed URL.

What is shown (:mod:`occdiff.client.view.frames` names every entity): observed voxels green,
predicted voxels red shaded by probability, the frontiers and the cubes of each prediction round,
the trajectory, and per-round metrics as time series, on two timelines: ``pose`` (every pose) and
``round`` (one frame per prediction round whose requests have all ended).

This package imports neither rerun nor numpy until a view is opened: ``occdiff.client`` stays light.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from occdiff.shared.errors import ConfigError

__all__ = ["DEFAULT_GRPC_PORT", "DEFAULT_WEB_PORT", "VIEW_HELP", "NullView", "ViewSpec", "add_view_argument",
           "open_view", "parse_view"]

DEFAULT_WEB_PORT = 9090  # rerun's own defaults
DEFAULT_GRPC_PORT = 9876

VIEW_HELP = ("a live 3D view (needs occdiff[view], the rerun SDK): 'rerun[:PORT]' starts the rerun viewer here "
             f"(or streams to one already listening on 127.0.0.1:PORT, default {DEFAULT_GRPC_PORT}); "
             "'rerun+save:PATH.rrd' writes a recording headless, opened later with `rerun PATH.rrd`; "
             "'rerun+serve[:WEB_PORT[:GRPC_PORT]]' serves it to a browser on 127.0.0.1 (default ports "
             f"{DEFAULT_WEB_PORT} and {DEFAULT_GRPC_PORT}; forward both over SSH from a workstation)")


@dataclass(frozen=True)
class ViewSpec:
    """A parsed ``--view`` value: ``mode`` ``spawn`` / ``save`` / ``serve``, the ``.rrd`` ``path``
    of ``save``, the ports of ``serve``."""

    mode: Literal["spawn", "save", "serve"]
    path: Path | None = None
    web_port: int = DEFAULT_WEB_PORT
    grpc_port: int = DEFAULT_GRPC_PORT


def _port(text: str, what: str, value: str) -> int:
    if not text.isdigit() or not 0 <= int(text) <= 65535:
        raise ConfigError(f"--view {value}: {what} must be a port number 0-65535 (0: any free one), got {text!r}",
                          field="view")
    return int(text)


def parse_view(value: str) -> ViewSpec:
    """A ``--view`` value as a :class:`ViewSpec` (:class:`~occdiff.shared.errors.ConfigError` when it is none)."""
    v = value.strip()
    if v == "rerun":
        return ViewSpec("spawn")
    if v.startswith("rerun:"):
        port = _port(v[len("rerun:"):], "PORT", value)
        if port == 0:
            raise ConfigError(f"--view {value}: the viewer listens on a port of its own: 1-65535", field="view")
        return ViewSpec("spawn", grpc_port=port)
    if v.startswith("rerun+save:"):
        path = v[len("rerun+save:"):]
        if not path.endswith(".rrd") or path == ".rrd":
            raise ConfigError(f"--view {value}: the recording is a .rrd file: rerun+save:PATH.rrd", field="view")
        return ViewSpec("save", path=Path(path))
    if v == "rerun+serve" or v.startswith("rerun+serve:"):
        ports = v[len("rerun+serve:"):].split(":") if v != "rerun+serve" else []
        if len(ports) > 2:
            raise ConfigError(f"--view {value}: expected rerun+serve[:WEB_PORT[:GRPC_PORT]]", field="view")
        web = _port(ports[0], "WEB_PORT", value) if ports else DEFAULT_WEB_PORT
        grpc = _port(ports[1], "GRPC_PORT", value) if len(ports) > 1 else DEFAULT_GRPC_PORT
        if web == grpc and web != 0:
            raise ConfigError(f"--view {value}: the web and gRPC ports must differ", field="view")
        return ViewSpec("serve", web_port=web, grpc_port=grpc)
    raise ConfigError(f"--view {value!r}: expected rerun[:PORT], rerun+save:PATH.rrd or "
                      "rerun+serve[:WEB_PORT[:GRPC_PORT]]",
                      field="view")


def add_view_argument(group: Any) -> None:
    """Add ``--view`` to an argparse parser or argument group."""
    group.add_argument("--view", default=None, metavar="SPEC", help=VIEW_HELP)


class NullView:
    """No view: what :func:`open_view` returns without ``--view``."""

    def attach(self, loop: Any) -> None:
        pass

    def describe(self) -> str:
        return ("live 3D view: none; `--view rerun+save:run.rrd` records one (open it with `rerun run.rrd`), "
                "`--view rerun` streams to the rerun viewer, `--view rerun+serve` to a browser (pip install "
                "\"occdiff[view]\")")

    def close(self) -> None:
        pass

    def linger(self) -> None:
        pass

    def __enter__(self) -> NullView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_view(value: str | None, *, command: str, linger: bool = False, **kw: Any) -> Any:
    """Open the view ``--view value`` asks for (a :class:`NullView` for None): a context manager whose
    ``attach(loop)`` adds it to a :class:`~occdiff.client.robot.RobotLoop`'s observers.

    ``command`` names the program in what the view prints; ``linger``: a served view stays up after
    ``close()`` until ``linger()`` has waited for Ctrl-C (when standard input is a terminal); ``kw``: :class:`~occdiff.client.view.frames.FrameBuilder`
    settings. Raises :class:`~occdiff.shared.errors.ConfigError` for a bad value, a missing rerun SDK or a
    viewer that cannot start.
    """
    if value is None:
        return NullView()
    spec = parse_view(value)
    try:
        import rerun  # noqa: F401
    except ImportError as exc:
        raise ConfigError(f"--view {value} needs the rerun SDK, which is not installed ({exc}): "
                          "pip install \"occdiff[view]\"", field="view") from None
    from occdiff.client.view.frames import FrameBuilder, LiveView
    from occdiff.client.view.rerun_sink import RerunSink

    sink = RerunSink(spec, command=command, linger=linger)
    sink.start()
    return LiveView(FrameBuilder(**kw), sink)
