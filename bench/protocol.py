"""Protocol benchmark: the msgspec codec against the codec it replaced, side by side in one run.

The previous codec (``shared/protocol.py`` and ``shared/cube.py`` at ``--before``, read from git) is
loaded as a module of its own; both decode the same golden v1 messages (``tests/shared/golden``).
Rounds interleave old and new so that drift hits both alike. Timed, per message:

1. **decode**: decode + validate one request (the issue's target: msgspec at least as fast);
2. **server**: decode a request and unpack its bit-planes into the engine's masks;
3. **client**: build a request from a ternary cube and encode it (the old Zenoh client also decoded its
   own payload before sending);
4. **reply**: decode a reply and unpack its samples.

    python -m occdiff.bench.protocol --json bench/results/protocol-cpu.json
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import json
import statistics
import subprocess
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from occdiff.bench import module_main
from occdiff.shared import protocol as new
from occdiff.shared.machine import describe_machine as machine

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "shared" / "golden"
BEFORE = "a82e43b"  # the last commit with the hand-written codec


def load_before(rev: str) -> types.ModuleType:
    """``shared/protocol.py`` as it was at ``rev``, over ``shared/cube.py`` of the same commit."""
    def source(path: str) -> str:
        return subprocess.run(["git", "-C", str(ROOT), "show", f"{rev}:{path}"], check=True, capture_output=True,
                              text=True).stdout

    mods = {}
    for name, path in (("occdiff_before_cube", "shared/cube.py"), ("occdiff_before_protocol", "shared/protocol.py")):
        text = source(path).replace("from occdiff.shared.cube import", "from occdiff_before_cube import")
        mod = types.ModuleType(name)
        mod.__file__ = f"<{rev}:{path}>"
        sys.modules[name] = mod
        exec(compile(text, mod.__file__, "exec"), mod.__dict__)  # noqa: S102 - our own file from git
        mods[name] = mod
    return mods["occdiff_before_protocol"]


def timed(fn: Callable[[], Any], inner: int) -> float:
    """Seconds per call of ``fn``, over ``inner`` calls."""
    t = time.perf_counter()
    for _ in range(inner):
        fn()
    return (time.perf_counter() - t) / inner


def phases(mod: Any, request: bytes, reply: bytes, cube: np.ndarray, kw: dict[str, Any],
           zenoh_self_check: bool) -> dict[str, Callable[[], Any]]:
    def server() -> Any:
        req = mod.decode(request)
        if hasattr(req, "masks"):
            return req.masks()
        from occdiff_before_cube import unpack_mask  # what the old service's to_job did after decode

        return (unpack_mask(req.occupied, req.geometry.shape), unpack_mask(req.free, req.geometry.shape))

    def client() -> Any:
        data = mod.encode(mod.PredictRequest.from_cube(cube, **kw))
        if zenoh_self_check:
            mod.decode(data, expect=mod.PredictRequest)
        return data

    return {"decode": lambda: mod.decode(request), "server": server, "client": client,
            "reply": lambda: mod.decode(reply).occupied()}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--before", default=BEFORE, help="git revision of the codec to compare against")
    parser.add_argument("--rounds", type=int, default=41, help="interleaved old/new rounds")
    parser.add_argument("--inner", type=int, default=200, help="calls per timing")
    parser.add_argument("--json", type=Path, help="write the results here")


def run(args: argparse.Namespace) -> int:
    host = {**machine(), "msgspec": importlib.metadata.version("msgspec"), "msgpack": importlib.metadata.version("msgpack")}
    old = load_before(args.before)
    cases = {name: ((GOLDEN / f"request_{name}.msgpack").read_bytes(), (GOLDEN / f"response_{name}.msgpack").read_bytes())
             for name in ("rc", "small")}
    results: dict[str, Any] = {}
    for case, (request, reply) in cases.items():
        req = new.decode(request)
        assert isinstance(req, new.PredictRequest)
        kw = dict(request_id=req.request_id, robot_id=req.robot_id, geometry=req.geometry, origin=req.origin,
                  n_samples=req.n_samples)
        cube = req.cube()
        old_kw = dict(kw, geometry=sys.modules["occdiff_before_cube"].CubeGeometry(
            shape=req.geometry.shape, voxel_size=req.geometry.voxel_size, z_below=req.geometry.z_below))
        sides = {"before": phases(old, request, reply, cube, old_kw, zenoh_self_check=True),
                 "msgspec": phases(new, request, reply, cube, kw, zenoh_self_check=False)}
        for phase in sides["before"]:
            times: dict[str, list[float]] = {"before": [], "msgspec": []}
            for side in sides:
                timed(sides[side][phase], args.inner)  # warm
            for _ in range(args.rounds):
                for side in sides:
                    times[side].append(timed(sides[side][phase], args.inner))
            med = {side: statistics.median(ts) * 1e6 for side, ts in times.items()}
            results[f"{case}/{phase}"] = {
                "before_median_us": round(med["before"], 3), "msgspec_median_us": round(med["msgspec"], 3),
                "speedup": round(med["before"] / med["msgspec"], 2),
                "before_min_us": round(min(times["before"]) * 1e6, 3),
                "msgspec_min_us": round(min(times["msgspec"]) * 1e6, 3)}
            r = results[f"{case}/{phase}"]
            print(f"{case:6s} {phase:7s} before {r['before_median_us']:9.2f} us  msgspec {r['msgspec_median_us']:9.2f} us"
                  f"  x{r['speedup']}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        sizes = {name: {"request_bytes": len(q), "reply_bytes": len(r)} for name, (q, r) in cases.items()}
        args.json.write_text(json.dumps({"bench": "protocol", "machine": host, "args": {
            "before": args.before, "rounds": args.rounds, "inner": args.inner}, "messages": sizes,
            "results": results}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(module_main(add_arguments, run, __doc__.splitlines()[0]))
