"""View frames into the rerun SDK: a recording stream fed by one thread, and the rerun processes it
talks to.

The robot loop only builds frames (:mod:`occdiff.client.view.frames`) and puts them in a bounded
queue: a full queue drops its oldest frame (counted in :attr:`RerunSink.dropped`), so a slow viewer
never holds the loop back. One thread turns frames into rerun calls. At the end the queue is
emptied (nothing dropped), the stream flushed and closed.

Where the stream goes (:class:`~occdiff.client.view.ViewSpec`):

- ``save``: a file sink (``.rrd``); nothing else runs;
- ``spawn``: a rerun viewer started here (``rerun --bind 127.0.0.1 --port 9876``), left open when
  the run ends (a viewer already listening there is used instead);
- ``serve``: ``rerun --serve-web --bind 127.0.0.1``: its gRPC proxy buffers the recording (1 GiB at
  most, the oldest dropped past that) for web viewers, which it serves too; it stops when the sink
  closes, or with ``linger`` at :meth:`RerunSink.linger` (after Ctrl-C when standard input is a
  terminal), and at the latest when the program exits.

Every process started listens on 127.0.0.1 only (the SDK's own serving functions bind every
interface, so the rerun command line is run instead, the binary the ``rerun-sdk`` wheel ships).
"""

from __future__ import annotations

import atexit
import importlib.util
import logging
import os
import re
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import deque
from pathlib import Path
from typing import Any
from urllib.parse import quote

import rerun as rr
import rerun.blueprint as rrb

from occdiff.client.view import ViewSpec
from occdiff.client.view.frames import Entry, ViewFrame
from occdiff.shared.errors import ConfigError

__all__ = ["QUEUE_DEPTH", "RerunSink", "blueprint", "rerun_binary"]

log = logging.getLogger(__name__)

QUEUE_DEPTH = 8  # frames waiting for the logging thread at most (each at most 2 layers of max_points voxels)
START_TIMEOUT_S = 20.0
SERVER_MEMORY_LIMIT = "1GiB"
VIEWER_SETTLE_S = 2.0  # a viewer that cannot open its window quits within a fraction of a second of binding


def rerun_binary() -> str:
    """The rerun command-line binary of the installed ``rerun-sdk`` (its ``rerun_cli`` package), else
    ``rerun`` on the PATH."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.submodule_search_locations:
        for folder in spec.submodule_search_locations:
            exe = Path(folder) / ("rerun.exe" if sys.platform.startswith("win") else "rerun")
            if exe.is_file():
                return str(exe)
    found = shutil.which("rerun")
    if found is None:
        raise ConfigError("the rerun command-line viewer is not installed (it comes with rerun-sdk): "
                          "pip install \"occdiff[view]\"", field="view")
    return found


def _listening(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def blueprint() -> Any:
    """The default layout: the 3D map beside the round, IoU and map-size plots and the event log."""
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Spatial3DView(origin="world", name="map"),
        rrb.Vertical(rrb.TimeSeriesView(origin="metrics/round", name="rounds"),
                     rrb.TimeSeriesView(origin="metrics/iou", name="IoU"),
                     rrb.TimeSeriesView(origin="metrics/map", name="map size"),
                     rrb.TextLogView(origin="events", name="events")),
        column_shares=[3, 2]))


def _archetype(e: Entry) -> Any:
    d = e.data
    if e.kind == "points":
        return rr.Points3D(d["positions"], colors=d.get("colors"), radii=d.get("radii"))
    if e.kind == "boxes":
        return rr.Boxes3D(mins=d["mins"], sizes=d["sizes"], colors=d.get("colors"), labels=d.get("labels"))
    if e.kind == "strip":
        return rr.LineStrips3D(d["strips"], colors=d.get("colors"), radii=d.get("radii"))
    if e.kind == "scalar":
        return rr.Scalars(d["value"])
    if e.kind == "text":
        return rr.TextLog(d["text"], level=d.get("level"))
    if e.kind == "coordinates":
        return rr.ViewCoordinates.RIGHT_HAND_Z_UP
    raise ValueError(f"unknown view entry kind {e.kind!r}")


class RerunSink:
    """A rerun recording stream with a bounded queue and one logging thread.

    Args:
        spec: where the stream goes.
        command: the program's name in the lines printed (``occdiff robot``).
        linger: ``serve``: after the run, keep serving until Ctrl-C when standard input is a terminal.
        queue_depth: frames waiting at most (the oldest is dropped past that).
    """

    def __init__(self, spec: ViewSpec, *, command: str, linger: bool = False, queue_depth: int = QUEUE_DEPTH) -> None:
        self.spec, self.command, self._linger = spec, command, linger
        self.queue_depth = queue_depth
        self.logged = 0
        self.dropped = 0
        self.errors = 0
        self.url: str | None = None
        self.web_url: str | None = None
        self.proc: subprocess.Popen[bytes] | None = None
        self._proc_log: Path | None = None
        self._q: deque[ViewFrame] = deque()
        self._cv = threading.Condition()
        self._stop = False
        self._thread: threading.Thread | None = None
        self.rec: Any = None

    def _say(self, text: str) -> None:
        print(f"{self.command}: {text}", flush=True)

    # ------------------------------------------------------------------ start
    def start(self) -> RerunSink:
        spec = self.spec
        if spec.mode == "spawn":
            self._start_viewer()
        elif spec.mode == "serve":
            self._start_server()
        rec = rr.RecordingStream("occdiff", recording_id=str(uuid.uuid4()))
        if spec.mode == "save":
            assert spec.path is not None
            spec.path.parent.mkdir(parents=True, exist_ok=True)
            rec.save(spec.path, default_blueprint=blueprint())
        else:
            rec.connect_grpc(self.url, default_blueprint=blueprint())
        rec.send_recording_name(self.command)
        self.rec = rec
        self._thread = threading.Thread(target=self._work, name="occdiff-view", daemon=True)
        self._thread.start()
        if spec.mode == "save":
            self._say(f"live view recorded to {spec.path} (open it with `rerun {spec.path}`)")
        elif spec.mode == "serve":
            self._say(f"live view served at {self.web_url} (web viewer on 127.0.0.1:{spec.web_port}, its data on "
                      f"127.0.0.1:{spec.grpc_port}; from a workstation: ssh -L {spec.web_port}:127.0.0.1:"
                      f"{spec.web_port} -L {spec.grpc_port}:127.0.0.1:{spec.grpc_port} THIS_HOST, then open that URL)")
        return self

    def _launch(self, args: list[str], what: str, ports: tuple[int, ...], *, settle_s: float = 0.0) -> None:
        """Start the rerun binary and wait until it listens on ``ports``, then ``settle_s`` more while it
        stays up (the viewer binds its port before it opens its window, and can fail at that)."""
        fd, name = tempfile.mkstemp(prefix="occdiff-rerun-", suffix=".log")
        self._proc_log = Path(name)
        with os.fdopen(fd, "wb") as out:
            # RERUN_APP_ONLY: what the SDK's own spawn sets (the process skips its analytics opt-in)
            self.proc = subprocess.Popen([rerun_binary(), *args], stdin=subprocess.DEVNULL, stdout=out,
                                         stderr=subprocess.STDOUT, start_new_session=True,
                                         env={**os.environ, "RERUN_APP_ONLY": "true"})
        atexit.register(self._stop_proc)
        end = time.monotonic() + START_TIMEOUT_S
        while not all(_listening(p) for p in ports):
            if self.proc.poll() is not None:
                raise ConfigError(f"{what} did not start: {self._last_error()}", field="view")
            if time.monotonic() > end:
                self._stop_proc()
                raise ConfigError(f"{what} did not listen on 127.0.0.1:{ports} within {START_TIMEOUT_S:g} s",
                                  field="view")
            time.sleep(0.1)
        end = time.monotonic() + settle_s
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise ConfigError(f"{what} did not start: {self._last_error()}", field="view")
            time.sleep(0.1)

    def _last_error(self) -> str:
        text = self._proc_log.read_text(errors="replace") if self._proc_log is not None else ""
        text = re.sub(r"\x1b\[[0-9;]*m", "", text)  # the binary colours its log
        lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
        errors = [ln for ln in lines if "error" in ln.lower()]
        return (errors or lines or ["no output"])[-1][-400:]

    def _start_viewer(self) -> None:
        port = self.spec.grpc_port
        self.url = f"rerun+http://127.0.0.1:{port}/proxy"
        if _listening(port):
            self._say(f"live view: streaming to the viewer already listening on 127.0.0.1:{port}")
            return
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
            raise ConfigError("--view rerun opens the rerun viewer, which needs a display (neither DISPLAY nor "
                              "WAYLAND_DISPLAY is set): record with --view rerun+save:PATH.rrd and open it where "
                              "there is one (`rerun PATH.rrd`), or serve it to a browser with --view rerun+serve",
                              field="view")
        self._launch(["--bind", "127.0.0.1", "--port", str(port), "--expect-data-soon"], "the rerun viewer", (port,),
                     settle_s=VIEWER_SETTLE_S)
        self._say(f"live view: the rerun viewer started (pid {self.proc.pid if self.proc else '?'}); it stays open "
                  "after the run")
        atexit.unregister(self._stop_proc)
        self.proc = None  # the viewer is the user's window: it outlives the run

    def _start_server(self) -> None:
        spec = self.spec
        web = spec.web_port or _free_port()
        grpc = spec.grpc_port or _free_port()
        for port in (web, grpc):
            if _listening(port):
                raise ConfigError(f"--view rerun+serve: port {port} on 127.0.0.1 is taken; choose others with "
                                  "rerun+serve:WEB_PORT:GRPC_PORT (0: any free one)", field="view")
        self.spec = spec = ViewSpec("serve", web_port=web, grpc_port=grpc)
        self._launch(["--serve-web", "--bind", "127.0.0.1", "--port", str(grpc), "--web-viewer-port", str(web),
                      "--server-memory-limit", SERVER_MEMORY_LIMIT], "the rerun web server", (web, grpc))
        self.url = f"rerun+http://127.0.0.1:{grpc}/proxy"
        self.web_url = f"http://127.0.0.1:{web}/?url={quote(self.url, safe='')}"

    # ------------------------------------------------------------------ frames
    def put(self, frame: ViewFrame) -> None:
        """Queue a frame for the logging thread; a full queue drops its oldest (counted)."""
        with self._cv:
            if self._stop:
                return
            if len(self._q) >= self.queue_depth:
                self._q.popleft()
                self.dropped += 1
            self._q.append(frame)
            self._cv.notify()

    def _work(self) -> None:
        while True:
            with self._cv:
                while not self._q and not self._stop:
                    self._cv.wait()
                if not self._q:
                    return
                frame = self._q.popleft()
            try:
                self._log(frame)
                self.logged += 1
            except Exception:  # a bad frame must not end the view
                self.errors += 1
                if self.errors == 1:
                    log.exception("the live view failed to log a frame (further failures counted)")

    def _log(self, frame: ViewFrame) -> None:
        rec = self.rec
        rec.reset_time()
        for timeline, value in frame.times.items():
            rec.set_time(timeline, sequence=value)
        static = not frame.times
        for e in frame.entries:
            rec.log(e.path, _archetype(e), static=static)

    # ------------------------------------------------------------------ end
    def describe(self) -> str:
        s = self.spec
        where = (f"recorded to {s.path}: open it with `rerun {s.path}`" if s.mode == "save"
                 else f"served at {self.web_url}" if s.mode == "serve" else f"streamed to the rerun viewer ({self.url})")
        return (f"live 3D view (rerun): {where}; {self.logged} frame(s) logged, {self.dropped} dropped (queue full)"
                + (f", {self.errors} failed" if self.errors else ""))

    def _stop_proc(self) -> None:
        """Stop the server this sink started (registered at exit too, so none outlives the program)."""
        p, self.proc = self.proc, None
        if p is None:
            return
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
        if self._proc_log is not None:
            self._proc_log.unlink(missing_ok=True)

    def close(self) -> None:
        """Log what is queued, flush and close the stream; stop a server this sink started."""
        with self._cv:
            if self._stop:
                return
            self._stop = True
            self._cv.notify()
        if self._thread is not None:
            self._thread.join()
        try:
            if self.rec is not None:
                self.rec.flush(timeout_sec=30.0)
                self.rec.disconnect()
        except Exception as exc:  # e.g. a viewer closed meanwhile: the run's own results stand
            log.error("the live view did not flush: %s", exc)
        if not self._linger:
            self._stop_proc()

    def linger(self) -> None:
        """``serve`` with ``linger``: keep serving until Ctrl-C when standard input is a terminal; then
        (and in every other case) stop the server."""
        p = self.proc
        if p is not None and p.poll() is None and self._linger and sys.stdin is not None and sys.stdin.isatty():
            self._say(f"the live view stays served at {self.web_url} until Ctrl-C")
            try:
                while p.poll() is None:
                    time.sleep(0.5)
            except KeyboardInterrupt:
                pass
        self._stop_proc()
