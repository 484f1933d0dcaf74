"""``occdiff loadtest``: N simulated robots drive a prediction server through the real transports.

Each robot is its own :class:`~occdiff.client.transports.client.PredictionClient` (its own Zenoh
session or HTTP connection pool) and sends cubes cut from simple synthetic rooms: a floor about a
metre below the sensor, walls with a door, a few boxes, observed from the cube's centre by a 2-D
line-of-sight test within a random range. Offered load is open loop (``--rate R`` requests per
second per robot, evenly spaced with jitter) or closed loop (``--rate 0``: each robot keeps
``--in-flight`` requests outstanding). A closed-loop robot whose request was shed waits the server's
``Retry-After`` before it sends again, as a well-behaved client does (``--ignore-retry-after`` resends
at once, to see what a storm of impatient clients does to a server).

Every response is checked against its request: request id, robot id, geometry, origin, sample
count, and every observed voxel preserved (observed occupied predicted occupied, observed free
predicted free) in every sample. The report gives throughput, latency p50/p90/p99 of the
accepted requests, errors by code, shed requests, lost and mismatched responses, the server's own
queue/compute timings and batch sizes, and the resident memory of this process (and of the
server with ``--server-pid``) sampled over the run.

Examples::

    occdiff loadtest --url http://127.0.0.1:8000 --robots 8 --duration 30 --rate 0.5 --json out/load.json
    occdiff loadtest --zenoh tcp/127.0.0.1:7447 --robots 8 --duration 30 --rate 0 --json out/load.json
"""

from __future__ import annotations

import argparse
import heapq
import json
import os
import queue
import threading
import time
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.client.checks import check_fields, positive
from occdiff.shared.cube import FREE, OCCUPIED, CubeGeometry
from occdiff.shared.errors import ConfigError, OccdiffError
from occdiff.shared.machine import describe_machine
from occdiff.shared.protocol import PredictRequest, PredictResponse

__all__ = [
    "LoadConfig",
    "add_arguments",
    "latency_summary",
    "room_cube",
    "run",
    "run_loadtest",
    "verify_response",
]


# ------------------------------------------------------------------------------------ cubes


def room_cube(rng: np.random.Generator, geometry: CubeGeometry) -> npt.NDArray[np.uint8]:
    """A plausible observed ternary cube ``[z, x, y]`` (uint8) of a synthetic room.

    The sensor sits at the cube's centre column and centre height, 0.9-1.1 m above the floor.
    A column is observed when the 2-D segment from the sensor to it crosses no wall and it lies
    within a random range (2-3.2 m): its floor voxel and the voxels of boxes in it are occupied,
    the rest free; the first wall column on the way is occupied; the rest is unknown.
    """
    nz, nx, ny = geometry.shape
    vs = geometry.voxel_size
    kc = min(nz - 1, int(round(geometry.z_below / vs)))  # sensor height index
    kf = int(np.clip(round((geometry.z_below - rng.uniform(0.9, 1.1)) / vs), 0, nz - 1))
    occ = np.zeros((nz, nx, ny), dtype=bool)
    occ[kf] = True
    walls = np.zeros((nx, ny), dtype=bool)
    cx, cy = nx // 2, ny // 2
    x0, x1 = rng.integers(1, max(2, cx - 3)), rng.integers(min(nx - 2, cx + 3), nx - 1)
    y0, y1 = rng.integers(1, max(2, cy - 3)), rng.integers(min(ny - 2, cy + 3), ny - 1)
    walls[x0, y0:y1 + 1] = walls[x1, y0:y1 + 1] = True
    walls[x0:x1 + 1, y0] = walls[x0:x1 + 1, y1] = True
    door = rng.integers(y0 + 1, max(y0 + 2, y1 - 8))
    walls[x1, door:door + max(1, int(0.9 / vs))] = False  # a 0.9 m doorway
    occ[kf:, walls] = True
    for _ in range(int(rng.integers(1, 4))):  # boxes on the floor, below the sensor
        bx, by = rng.integers(x0 + 1, max(x0 + 2, x1 - 2)), rng.integers(y0 + 1, max(y0 + 2, y1 - 2))
        sx, sy = rng.integers(2, 8), rng.integers(2, 8)
        if abs(bx - cx) < 3 and abs(by - cy) < 3:
            continue  # keep the sensor's own cell clear
        h = int(rng.integers(2, max(3, kc - kf)))
        occ[kf + 1:kf + 1 + h, bx:bx + sx, by:by + sy] = True

    # line of sight in the x-y plane: sample each segment sensor -> column, blocked by walls
    gx, gy = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    t = np.linspace(0.0, 1.0, 2 * max(nx, ny), endpoint=False)[1:]
    px = np.rint(cx + (gx[..., None] - cx) * t).astype(np.intp)
    py = np.rint(cy + (gy[..., None] - cy) * t).astype(np.intp)
    own = (px == gx[..., None]) & (py == gy[..., None])  # a wall column does not hide itself
    blocked = (walls[px, py] & ~own).any(axis=-1)
    dist = np.hypot(gx - cx, gy - cy) * vs
    seen = (~blocked) & (dist <= rng.uniform(2.0, 3.2))
    cube = np.zeros((nz, nx, ny), dtype=np.uint8)
    col = np.broadcast_to(seen, (nz, nx, ny))
    cube[col] = FREE
    cube[col & occ] = OCCUPIED
    cube[:kf, :, :] = np.where(col[:kf], 0, cube[:kf])  # below the floor stays unknown
    return cube


def verify_response(request: PredictRequest, response: PredictResponse) -> list[str]:
    """What is wrong with ``response`` as the answer to ``request`` (empty: nothing)."""
    problems = []
    for name in ("request_id", "robot_id", "geometry", "origin"):
        if getattr(response, name) != getattr(request, name):
            problems.append(name)
    if len(response.samples) != request.n_samples:
        problems.append("samples")
    if problems:
        return problems
    try:
        pred = response.occupied()
    except OccdiffError:
        return ["samples"]
    cube = request.cube()
    if not pred[:, cube == OCCUPIED].all():
        problems.append("observed_occupied")
    if pred[:, cube == FREE].any():
        problems.append("observed_free")
    return problems


# ------------------------------------------------------------------------------------ stats


def latency_summary(values: Any) -> dict[str, float | int | None]:
    """n, mean, p50, p90, p99, max of a list of seconds (None entries when empty)."""
    arr = np.asarray(list(values), dtype=np.float64)
    if arr.size == 0:
        return {"n": 0, "mean": None, "p50": None, "p90": None, "p99": None, "max": None}
    p50, p90, p99 = np.percentile(arr, [50, 90, 99])
    return {"n": int(arr.size), "mean": float(arr.mean()), "p50": float(p50), "p90": float(p90),
            "p99": float(p99), "max": float(arr.max())}


def _rss_mb(pid: int | None = None) -> float | None:
    try:
        with open(f"/proc/{pid or 'self'}/statm") as f:
            pages = int(f.read().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        return None


# ------------------------------------------------------------------------------------ run


@dataclass(frozen=True)
class LoadConfig:
    """One load test. ``url`` or ``zenoh`` picks the transport (exactly one).

    Attributes:
        robots: simulated robots, each with its own client.
        duration_s: seconds of offered load (results still in flight are then awaited).
        rate: requests per second per robot (open loop); 0: closed loop with ``in_flight``.
        in_flight: closed loop: requests each robot keeps outstanding; open loop: the most a
            robot has outstanding before it skips a send (counted as ``skipped``).
        n_samples, steps, sampler: what each request asks for (None: the server's default).
        deadline_s: per-request deadline given to the client.
        max_attempts: the client's bounded retries (1: no retry, so shed requests show).
        honour_retry_after: closed loop: after a shed request, wait its ``retry_after_s`` (at most
            ``max_backoff_s``) before the next send; False: send again at once.
        cubes: distinct synthetic cubes per robot (cycled).
        server_pid: also sample this process's RSS (the server on this machine).
        progress: show a progress bar (plain lines when stderr is not a terminal).
    """

    url: str | None = None
    zenoh: str | None = None
    robots: int = positive(4, integer=True)
    duration_s: float = positive(10.0)
    rate: float = positive(1.0, allow_zero=True)
    in_flight: int = positive(1, integer=True)
    n_samples: int = positive(1, integer=True)
    steps: int | None = None
    sampler: str | None = None
    deadline_s: float = positive(30.0)
    max_attempts: int = positive(1, integer=True)
    honour_retry_after: bool = True
    max_backoff_s: float = positive(10.0, allow_zero=True)
    zenoh_config: str | None = None
    token: str | None = None
    seed: int = 0
    cubes: int = positive(16, integer=True)
    server_pid: int | None = None
    rss_every_s: float = positive(0.5)
    progress: bool = True
    robot_prefix: str = "load"

    def __post_init__(self) -> None:
        if (self.url is None) == (self.zenoh is None):
            raise ConfigError("give exactly one of url (HTTP) or zenoh (endpoint)")
        check_fields(self)


@dataclass
class _Robot:
    index: int
    client: Any
    cubes: list[npt.NDArray[np.uint8]]
    origins: list[tuple[int, int, int]]
    outstanding: int = 0
    sent: int = 0


@dataclass
class _Tally:
    latencies: list[float] = field(default_factory=list)
    timeline: list[tuple[float, float, str]] = field(default_factory=list)  # (t, latency, code|"ok")
    errors: Counter[str] = field(default_factory=Counter)
    problems: Counter[str] = field(default_factory=Counter)
    transports: Counter[str] = field(default_factory=Counter)
    attempts: Counter[int] = field(default_factory=Counter)
    queued: list[float] = field(default_factory=list)
    compute: list[float] = field(default_factory=list)
    batch: Counter[int] = field(default_factory=Counter)
    batch_compute: dict[int, list[float]] = field(default_factory=dict)
    done_at: list[tuple[float, int]] = field(default_factory=list)  # (completion time, samples)
    samples_ok: int = 0
    backoffs: int = 0  # closed loop: sends put off by a shed reply's Retry-After
    backoff_s: float = 0.0
    finished: int = 0
    mismatched: int = 0




def run_loadtest(cfg: LoadConfig) -> dict[str, Any]:
    """Run one load test and return its report (a JSON-able dict)."""
    from occdiff.client.transports import ClientConfig, PredictionClient

    rng = np.random.default_rng(cfg.seed)
    robots: list[_Robot] = []
    done: queue.SimpleQueue[Any] = queue.SimpleQueue()
    tally = _Tally()
    lock = threading.Lock()
    t_start = time.monotonic()

    try:
        for i in range(cfg.robots):
            ccfg = ClientConfig(robot_id=f"{cfg.robot_prefix}{i}", zenoh=(cfg.zenoh,) if cfg.zenoh else (),
                                http=(cfg.url,) if cfg.url else (), token=cfg.token, deadline_s=cfg.deadline_s,
                                max_attempts=cfg.max_attempts, max_results=0, zenoh_config=cfg.zenoh_config,
                                http_max_in_flight=max(1, cfg.in_flight))
            robots.append(_Robot(i, PredictionClient(ccfg), [], []))
        if cfg.zenoh:
            for r in robots:
                r.client._zenoh.wait_for_servers(1, timeout_s=10.0)
        info = robots[0].client.model_info(timeout_s=10.0)
        geometry = info.geometry
        for r in robots:
            r.cubes = [room_cube(rng, geometry) for _ in range(cfg.cubes)]
            r.origins = [tuple(int(v) for v in rng.integers(-500, 500, size=3)) for _ in range(cfg.cubes)]  # type: ignore[misc]

        rss_client: list[tuple[float, float]] = []
        rss_server: list[tuple[float, float]] = []
        stop = threading.Event()

        def sample_rss() -> None:
            while not stop.is_set():
                t = time.monotonic() - t0
                v = _rss_mb()
                if v is not None:
                    rss_client.append((t, v))
                if cfg.server_pid:
                    s = _rss_mb(cfg.server_pid)
                    if s is not None:
                        rss_server.append((t, s))
                stop.wait(cfg.rss_every_s)

        def on_result(res: Any) -> None:
            robot, t_sent = res.tag
            with lock:
                tally.finished += 1
                robot.outstanding -= 1
                tally.attempts[res.attempts] += 1
                if res.ok:
                    problems = verify_response(res.request, res.response)
                    if problems:
                        tally.mismatched += 1
                        tally.problems.update(problems)
                    tally.latencies.append(res.latency_s)
                    tally.timeline.append((t_sent, res.latency_s, "ok"))
                    tally.transports[res.transport] += 1
                    tally.samples_ok += len(res.response.samples)
                    tally.done_at.append((t_sent + res.latency_s, len(res.response.samples)))
                    tm = res.response.timings
                    tally.queued.append(tm.queued_s)
                    tally.compute.append(tm.compute_s)
                    tally.batch[tm.batch_size] += 1
                    tally.batch_compute.setdefault(tm.batch_size, []).append(tm.compute_s)
                else:
                    tally.errors[res.error.code] += 1
                    tally.timeline.append((t_sent, res.latency_s, res.error.code))
            retry = getattr(res.error, "retry_after_s", None)  # only shed replies carry one
            pause = min(float(retry), cfg.max_backoff_s) if retry and cfg.honour_retry_after else 0.0
            done.put((robot, pause))

        def send(robot: _Robot) -> bool:
            with lock:
                if robot.outstanding >= cfg.in_flight:
                    return False
                robot.outstanding += 1
            k = robot.sent % cfg.cubes
            robot.sent += 1
            try:
                robot.client.submit_cube(robot.cubes[k], robot.origins[k], geometry=geometry,
                                         n_samples=cfg.n_samples, steps=cfg.steps, sampler=cfg.sampler,
                                         seed=int(rng.integers(0, 2**31)), callback=on_result,
                                         tag=(robot, time.monotonic() - t0))
            except OccdiffError as exc:  # bad input from this tool's own settings: count, carry on
                with lock:
                    robot.outstanding -= 1
                    tally.errors[exc.code] += 1
                    tally.finished += 1
            return True

        bar = None
        if cfg.progress:
            from occdiff.shared.progress import progress_bar

            bar = progress_bar(total=round(cfg.duration_s), desc="loadtest", unit="s", leave=False)
        t0 = time.monotonic()
        rss_thread = threading.Thread(target=sample_rss, name="occdiff-loadtest-rss", daemon=True)
        rss_thread.start()
        end = t0 + cfg.duration_s
        skipped = 0
        submitted = 0
        timers: list[tuple[float, int]] = []  # open loop: each robot's next send
        backoff: list[tuple[float, int]] = []  # closed loop: robots waiting out a Retry-After
        interval = 1.0 / cfg.rate if cfg.rate > 0 else 0.0
        if cfg.rate > 0:
            for r in robots:  # spread the robots' phases over one interval
                heapq.heappush(timers, (t0 + rng.uniform(0, interval), r.index))
        else:
            for r in robots:
                for _ in range(cfg.in_flight):
                    submitted += send(r)
        shown = 0
        while True:
            now = time.monotonic()
            if now >= end:
                break
            if bar is not None and int(now - t0) > shown:
                bar.update(int(now - t0) - shown)
                shown = int(now - t0)
            wait = min(end - now, 0.25, (timers[0][0] - now) if timers else 0.25,
                       (backoff[0][0] - now) if backoff else 0.25)
            try:
                robot, pause = done.get(timeout=max(0.0, wait))
            except queue.Empty:
                robot, pause = None, 0.0
            if robot is not None and cfg.rate == 0 and time.monotonic() < end:
                if pause > 0:
                    tally.backoffs += 1
                    tally.backoff_s += pause
                    heapq.heappush(backoff, (time.monotonic() + pause, robot.index))
                else:
                    submitted += send(robot)
            now = time.monotonic()
            while backoff and backoff[0][0] <= now and now < end:
                submitted += send(robots[heapq.heappop(backoff)[1]])
            while timers and timers[0][0] <= now and now < end:
                when, idx = heapq.heappop(timers)
                if send(robots[idx]):
                    submitted += 1
                else:
                    skipped += 1
                # jitter +-10% keeps robots from falling into lockstep
                heapq.heappush(timers, (when + interval * rng.uniform(0.9, 1.1), idx))
        offered_s = time.monotonic() - t0
        # let what is in flight finish (bounded by the deadline)
        drain_end = time.monotonic() + cfg.deadline_s + 2.0
        while time.monotonic() < drain_end:
            with lock:
                if tally.finished >= submitted:
                    break
            time.sleep(0.02)
        wall_s = time.monotonic() - t0
        stop.set()
        rss_thread.join(timeout=2)
        if bar is not None:
            bar.update(round(cfg.duration_s) - shown)
            bar.close()
        client_stats: Counter[str] = Counter()
        for r in robots:
            client_stats.update(r.client.stats)
    finally:
        for r in robots:
            r.client.close()

    with lock:
        ok = len(tally.latencies)
        report: dict[str, Any] = {
            "tool": "occdiff loadtest",
            "config": {k: v for k, v in asdict(cfg).items() if k != "token"},
            "machine": describe_machine(),
            "transport": "zenoh" if cfg.zenoh else "http",
            "model": {"model_id": info.model_id, "geometry": geometry.to_dict(),
                      "default_steps": info.default_steps},
            "offered_s": offered_s,
            "wall_s": wall_s,
            "submitted": submitted,
            "skipped_client_side": skipped,
            "backoffs": tally.backoffs,
            "backoff_s": tally.backoff_s,
            "finished": tally.finished,
            "ok": ok,
            "lost": submitted - tally.finished,
            "mismatched": tally.mismatched,
            "mismatch_kinds": dict(tally.problems),
            "errors": dict(tally.errors),
            "shed": tally.errors.get("overloaded", 0),
            "throughput_rps": ok / offered_s,
            "samples_per_s": tally.samples_ok / offered_s,
            "steady_samples_per_s": _steady_rate(tally.done_at),
            "latency_s": latency_summary(tally.latencies),
            "server_queued_s": latency_summary(tally.queued),
            "server_compute_s": latency_summary(tally.compute),
            "batch_sizes": {str(k): v for k, v in sorted(tally.batch.items())},
            "compute_s_by_batch_size": _by_batch(tally.batch_compute),
            "transports_used": dict(tally.transports),
            "attempts": {str(k): v for k, v in sorted(tally.attempts.items())},
            "client_stats": dict(client_stats),
            "rss_mb": {"client": _rss_report(rss_client), "server": _rss_report(rss_server)},
            "timeline": [[round(t, 4), round(lat, 5), code] for t, lat, code in tally.timeline],
        }
    report["setup_s"] = t0 - t_start
    return report


def _by_batch(batch_compute: dict[int, list[float]]) -> dict[str, dict[str, float]]:
    """Per batch size (samples): the server's median compute time and the engine rate it implies."""
    out = {}
    for b, xs in sorted(batch_compute.items()):
        med = float(np.median(xs))
        out[str(b)] = {"median_compute_s": med, "samples_per_s": b / med if med > 0 else float("nan"),
                       "requests": len(xs)}
    return out


def _steady_rate(done_at: list[tuple[float, int]], group_s: float = 0.05) -> float | None:
    """Samples per second between the first and the last completion, not counting the first
    completed batch (completions within ``group_s`` of the first): with batched serving this is
    the rate in steady state, free of the start-up and the batch cut off at the end."""
    if len(done_at) < 2:
        return None
    done = sorted(done_at)
    t_first, t_last = done[0][0], done[-1][0]
    if t_last - t_first <= group_s:
        return None
    later = sum(n for t, n in done if t > t_first + group_s)
    return later / (t_last - t_first)


def _rss_report(samples: list[tuple[float, float]]) -> dict[str, Any] | None:
    if not samples:
        return None
    vals = [v for _, v in samples]
    k = max(1, len(vals) // 4)
    return {"first": vals[0], "last": vals[-1], "max": max(vals), "min": min(vals),
            "first_quarter_mean": float(np.mean(vals[:k])), "last_quarter_mean": float(np.mean(vals[-k:])),
            "samples": [[round(t, 2), round(v, 2)] for t, v in samples]}


def plot_report(report: dict[str, Any], path: Path) -> None:
    """Latency of every request over the run (accepted and failed) and the latency CDF, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tl = report["timeline"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    ok = [(t, lat) for t, lat, c in tl if c == "ok"]
    bad = [(t, lat, c) for t, lat, c in tl if c != "ok"]
    if ok:
        ax1.scatter([t for t, _ in ok], [lat for _, lat in ok], s=6, label="accepted", color="tab:blue")
    for code in sorted({c for _, _, c in bad}):
        pts = [(t, lat) for t, lat, c in bad if c == code]
        ax1.scatter([t for t, _ in pts], [lat for _, lat in pts], s=6, marker="x", label=code)
    ax1.set_xlabel("sent at (s)")
    ax1.set_ylabel("latency (s)")
    ax1.set_title(f"{report['transport']}: {report['config']['robots']} robots, {report['ok']} ok, "
                  f"{report['shed']} shed")
    if tl:
        ax1.legend(loc="upper left", fontsize=8)
    lats = np.sort([lat for _, lat in ok])
    if lats.size:
        ax2.plot(lats, np.arange(1, lats.size + 1) / lats.size)
        for q in ("p50", "p90", "p99"):
            v = report["latency_s"][q]
            ax2.axvline(v, ls="--", lw=0.8, color="gray")
            ax2.text(v, 0.02, q, rotation=90, fontsize=8)
    ax2.set_xlabel("latency of accepted requests (s)")
    ax2.set_ylabel("fraction")
    ax2.set_title(f"{report['throughput_rps']:.2f} req/s, {report['samples_per_s']:.2f} samples/s")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------------------------ CLI


def add_arguments(parser: argparse.ArgumentParser) -> None:
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--url", help="HTTP server base URL, e.g. http://127.0.0.1:8000")
    where.add_argument("--zenoh", metavar="ENDPOINT", help="Zenoh router endpoint, e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--robots", type=int, default=4, help="simulated robots (default 4)")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds of offered load (default 10)")
    parser.add_argument("--rate", type=float, default=1.0,
                        help="requests per second per robot; 0 = closed loop (default 1)")
    parser.add_argument("--in-flight", type=int, default=1,
                        help="closed loop: requests each robot keeps outstanding; open loop: the most "
                             "outstanding before a send is skipped (default 1)")
    parser.add_argument("--samples", type=int, default=1, help="samples per request (default 1)")
    parser.add_argument("--steps", type=int, default=None, help="diffusion steps (default: the server's)")
    parser.add_argument("--sampler", choices=("ddpm", "ddim", "dpmsolver"), default=None)
    parser.add_argument("--deadline", type=float, default=30.0, help="per-request deadline, s (default 30)")
    parser.add_argument("--retries", type=int, default=0,
                        help="re-sends allowed per request (default 0, so shed requests show as shed)")
    parser.add_argument("--zenoh-config", default=None, metavar="FILE",
                        help="Zenoh JSON5 file for tls/ endpoints (default: $OCCDIFF_ZENOH_CONFIG)")
    parser.add_argument("--ignore-retry-after", action="store_true",
                        help="closed loop: send again at once after a shed reply instead of waiting its "
                             "Retry-After (a storm of impatient clients)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--server-pid", type=int, default=None, help="also sample this process's memory")
    parser.add_argument("--json", required=True, type=Path, help="write the report here")
    parser.add_argument("--png", type=Path, default=None, help="latency plot (default: next to --json)")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    cfg = LoadConfig(url=args.url, zenoh=args.zenoh, robots=args.robots, duration_s=args.duration, rate=args.rate,
                     in_flight=args.in_flight, n_samples=args.samples, steps=args.steps, sampler=args.sampler,
                     deadline_s=args.deadline, max_attempts=args.retries + 1, seed=args.seed,
                     honour_retry_after=not args.ignore_retry_after,
                     zenoh_config=args.zenoh_config or os.environ.get("OCCDIFF_ZENOH_CONFIG") or None,
                     token=os.environ.get("OCCDIFF_API_TOKEN") or None, server_pid=args.server_pid,
                     progress=not args.no_progress)
    report = run_loadtest(cfg)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(report, indent=1))
    png = args.png or args.json.with_suffix(".png")
    plot_report(report, png)
    lat = report["latency_s"]

    def fmt(v: float | None) -> str:
        return "-" if v is None else f"{v * 1e3:.1f} ms"

    print(f"{report['transport']}: {cfg.robots} robots, "
          f"{report['submitted']} sent, {report['ok']} ok, {report['shed']} shed, "
          f"{report['lost']} lost, {report['mismatched']} mismatched, errors {report['errors'] or '{}'}")
    print(f"throughput {report['throughput_rps']:.2f} req/s ({report['samples_per_s']:.2f} samples/s); "
          f"latency p50 {fmt(lat['p50'])}, p90 {fmt(lat['p90'])}, p99 {fmt(lat['p99'])}")
    print(f"report: {args.json}  plot: {png}")
    return 0 if report["lost"] == 0 and report["mismatched"] == 0 else 1

