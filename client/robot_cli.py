"""``occdiff robot``: the online loop from the command line.

    occdiff robot --world env2 --server tcp/127.0.0.1:7447 --server http://127.0.0.1:8000 --out run/
    occdiff robot --recording scans/ --world env2 --server http://127.0.0.1:8000 --out run/   # scored on env2
    occdiff robot --recording run.bag --truth building.bt --server none --out run/              # sensor only
    occdiff robot --world building.bt --server none --out run/        # a tour planned on a real map

``--server`` takes Zenoh endpoints (``tcp/HOST:PORT``, optionally ``zenoh:``-prefixed: Zenoh first)
and HTTP base URLs (``http://...``: the fallback), repeated or comma-separated; ``none`` runs without
predictions. The bearer token for HTTP comes from ``--token`` or ``OCCDIFF_API_TOKEN``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Any

from occdiff.client.view import add_view_argument

__all__ = ["add_arguments", "add_server_arguments", "parse_servers", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_argument_group("input")
    src.add_argument("--world", default=None,
                     help="env1, env2, an int seed or a map file (.bt/.ot/.pcd/.ply/.npy): the building the "
                          "simulated robot drives, on a tour planned on it, and the ground truth (default env2); "
                          "with --recording, only the ground truth to score it against")
    src.add_argument("--recording", type=Path, default=None,
                     help="recorded input: a folder of PCD/PLY/npy clouds with poses.csv/poses.json, a ROS 1 .bag, "
                          "a ROS 2 bag folder (sqlite3 or MCAP) or a bare .mcap file")
    src.add_argument("--truth", type=Path, default=None,
                     help="ground-truth map file for --recording (.bt/.ot/.pcd/.ply/.npy); an OctoMap's free "
                          "leaves are free, voxels it has no leaf for are unknown and not scored")
    src.add_argument("--resample", choices=("centre", "any"), default=None,
                     help="how an OctoMap on another grid becomes 0.1 m voxels: centre (a voxel takes the leaf "
                          "its centre lies in; a smaller leaf goes to the voxel holding its centre) or any (a "
                          "voxel takes every leaf it overlaps) (default centre)")
    src.add_argument("--cloud-topic", default=None, help="bag: the PointCloud2 topic (default: the only one)")
    src.add_argument("--odom-topic", default=None, help="bag: the Odometry topic ('' for TF only)")
    src.add_argument("--map-frame", default=None, help="bag: the map frame (default: odometry's frame or TF root)")
    src.add_argument("--points-frame", choices=("sensor", "map"), default=None,
                     help="folder: the frame the clouds are in (default: poses.json's 'frame', else sensor)")
    src.add_argument("--max-poses", type=int, default=None, help="stop after this many poses")
    src.add_argument("--spacing", type=float, default=None, help="simulated poses every this many metres (default 0.5)")
    src.add_argument("--columns", type=int, default=None,
                     help="simulated LiDAR columns per revolution, 64 beams (default 1024)")
    pace = parser.add_argument_group("pacing (how the frames are timed; reported in metrics.json)")
    mode = pace.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="pacing", action="store_const", const="lockstep",
                      help="after each prediction round, wait for its answers before the next scan: every due "
                           "round goes out and results do not depend on machine speed (default with --recording)")
    mode.add_argument("--realtime", dest="pacing", action="store_const", const="realtime",
                      help="replay frames at the pace of their own timestamps (simulated worlds: one pose per "
                           "second); late frames are processed at once and counted")
    mode.add_argument("--unpaced", dest="pacing", action="store_const", const="unpaced",
                      help="as fast as frames can be mapped; rounds due while one is in flight are deferred "
                           "(default for simulated worlds)")
    pace.add_argument("--rate", type=float, default=None,
                      help="with --realtime (implied): play this many times faster than the timestamps")
    srv = parser.add_argument_group("server")
    add_server_arguments(srv, server_help="tcp/HOST:PORT (Zenoh) or http://HOST:PORT, repeatable or "
                                          "comma-separated; 'none': no predictions (required)",
                         robot_id_help="this robot's id (default robot)")
    srv.add_argument("--zenoh-config", default=None, metavar="FILE",
                     help="Zenoh JSON5 file for tls/ endpoints (CA, client certificate; docs/deployment.md) "
                          "(default: $OCCDIFF_ZENOH_CONFIG)")
    srv.add_argument("--deadline-s", type=float, default=15.0, help="budget of one request, seconds")
    pred = parser.add_argument_group("predictions")
    pred.add_argument("--merge", choices=("pmm", "osmm", "both"), default="pmm",
                      help="merge method; both: PMM primary and OSMM in a second map (default pmm)")
    add_pmm_probability_argument(pred)
    add_cube_anchor_argument(pred)
    pred.add_argument("--predict-every", type=int, default=4, help="poses between prediction rounds (0: never)")
    pred.add_argument("--rc-samples", type=int, default=5, help="samples per robot-centric cube (default %(default)s)")
    pred.add_argument("--fc-samples", type=int, default=5, help="samples per frontier-centric cube (default %(default)s)")
    pred.add_argument("--frontiers", type=int, default=3, help="frontier-centric cubes per round at most (n_max)")
    pred.add_argument("--no-rc", action="store_true", help="no robot-centric predictions")
    pred.add_argument("--no-fc", action="store_true", help="no frontier-centric predictions")
    pred.add_argument("--steps", type=int, default=None, help="diffusion steps (default: the server's)")
    pred.add_argument("--sampler", choices=("ddpm", "ddim", "dpmsolver"), default=None,
                      help="diffusion sampler (default: the server's)")
    out = parser.add_argument_group("output")
    out.add_argument("--out", type=Path, required=True, help="report folder")
    out.add_argument("--metrics-every", type=int, default=10, help="poses between evaluations (0: only at the end)")
    out.add_argument("--snapshots", type=int, default=4, help="Fig.-1-like snapshots during the run")
    out.add_argument("--drain-s", type=float, default=30.0, help="seconds to wait at the end for predictions")
    out.add_argument("--save-map", action="store_true", help="also write the primary map (map.npz) and map.ply")
    out.add_argument("--no-pictures", action="store_true", help="skip the PNG pictures")
    out.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_view_argument(out)


def add_server_arguments(group: Any, *, server_help: str, robot_id_help: str) -> None:
    """Add ``--server`` (read by :func:`parse_servers`), ``--robot-id`` and ``--token``, how a robot
    command reaches prediction servers, to an argparse parser or argument group."""
    group.add_argument("--server", action="append", default=None, help=server_help)
    group.add_argument("--robot-id", default="robot", help=robot_id_help)
    group.add_argument("--token", default=None, help="HTTP bearer token (default: $OCCDIFF_API_TOKEN)")


def parse_servers(values: list[str] | None) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """``(zenoh endpoints, http urls)`` from ``--server`` values; both empty for ``none``."""
    from occdiff.shared.errors import ConfigError

    if not values:
        raise ConfigError("--server is required: tcp/HOST:PORT (Zenoh), http://HOST:PORT, or 'none'", field="server")
    zenoh: list[str] = []
    http: list[str] = []
    items = [v.strip() for raw in values for v in raw.split(",") if v.strip()]
    if items == ["none"]:
        return (), ()
    for v in items:
        if v == "none":
            raise ConfigError("--server none cannot be combined with servers", field="server")
        if v.startswith(("http://", "https://")):
            http.append(v.rstrip("/"))
        elif v.startswith("zenoh:"):
            zenoh.append(v[len("zenoh:"):])
        elif v.startswith(("tcp/", "udp/", "tls/", "quic/", "unixsock-stream/")):
            zenoh.append(v)
        else:
            raise ConfigError(f"--server {v!r}: expected tcp/HOST:PORT (Zenoh), http://HOST:PORT or 'none'",
                              field="server")
    return tuple(zenoh), tuple(http)


def add_cube_anchor_argument(group: Any) -> None:
    """``--cube-anchor M|sensor`` (:attr:`RobotConfig.cube_anchor_m`), shared by ``occdiff robot`` and
    ``occdiff ros``."""
    group.add_argument("--cube-anchor", type=_anchor, default=1.0, metavar="M|sensor",
                       help="cut cubes as if the sensor stood M metres above the floor under the robot (estimated "
                            "from the map), whatever its mounting height; sensor: around the sensor (default 1.0)")


def add_pmm_probability_argument(group: Any) -> None:
    """``--pmm-probability`` (:attr:`RobotConfig.pmm_probability`), shared by ``occdiff robot`` and
    ``occdiff eval explore``."""
    from typing import get_args

    from occdiff.client.robot import PmmProbability, RobotConfig

    group.add_argument("--pmm-probability", choices=get_args(PmmProbability), default=RobotConfig.pmm_probability,
                       help="P(m|d) of a PMM update: fixed (0.55 / 0.45 per sample), model (the server's "
                            "calibrated probability cube, one update per prediction; fixed where the server has "
                            "none) or frequency (the samples' calibrated occupied fraction, one update per "
                            "prediction) (default %(default)s)")


def _anchor(text: str) -> float | None:
    """``--cube-anchor``: metres above the floor, or ``sensor``."""
    if text.strip().lower() == "sensor":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected metres (e.g. 1.0) or 'sensor', got {text!r}") from None
    from occdiff.client.robot import CUBE_ANCHOR_RANGE_M

    lo, hi = CUBE_ANCHOR_RANGE_M
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(f"expected {lo:g}-{hi:g} m or 'sensor', got {text!r}")
    return value


def _pacing(args: argparse.Namespace) -> tuple[str, float]:
    """``(pacing, rate)`` from the flags: recordings default to lockstep (an evaluation that any
    machine repeats), simulated worlds to unpaced (as before)."""
    from occdiff.shared.errors import ConfigError

    pacing = getattr(args, "pacing", None)
    rate = getattr(args, "rate", None)
    if rate is not None:
        if pacing not in (None, "realtime"):
            raise ConfigError(f"--rate paces by the timestamps: it goes with --realtime, not --{pacing}", field="rate")
        if not rate > 0:
            raise ConfigError(f"--rate must be a positive number, got {rate!r}", field="rate")
        pacing = "realtime"
    if pacing is None:
        pacing = "lockstep" if args.recording is not None else "unpaced"
    return pacing, 1.0 if rate is None else float(rate)


MAP_SUFFIXES = (".bt", ".ot", ".pcd", ".ply", ".npy")


def _refuse_meaningless(args: argparse.Namespace) -> None:
    """Raise :class:`~occdiff.shared.errors.ConfigError` for flags that cannot mean what they say together."""
    from occdiff.shared.errors import ConfigError

    if args.truth is not None and args.recording is None:
        raise ConfigError(f"--truth scores a recording and needs --recording; to drive the simulated robot through "
                          f"{args.truth}, give it as --world {args.truth} (it is then the ground truth too)",
                          field="truth")
    if args.truth is not None and args.world is not None:
        raise ConfigError("give either --world or --truth as the ground truth of a recording, not both", field="truth")
    if args.recording is not None:
        for flag in ("spacing", "columns"):
            if getattr(args, flag) is not None:
                raise ConfigError(f"--{flag} sets the simulated robot; a recording brings its own scans",
                                  field=flag)
    else:
        for flag in ("cloud_topic", "odom_topic", "map_frame", "points_frame"):
            if getattr(args, flag) is not None:
                raise ConfigError(f"--{flag.replace('_', '-')} describes a recording; there is no --recording",
                                  field=flag)
    if args.resample is not None:
        maps = [str(v) for v in (args.world, args.truth) if v is not None]
        if not any(m.lower().endswith((".bt", ".ot")) for m in maps):
            raise ConfigError("--resample says how an OctoMap (.bt/.ot) is read; no --world or --truth names one",
                              field="resample")


def _load_map(name: str, resample: str | None, *, plan: bool) -> object:
    """A simulated building (``env1``, ``env2``, a seed) or a map file as a world."""
    if not name.lower().endswith(MAP_SUFFIXES) and not Path(name).is_file():
        from occdiff.sim.buildings import make_world

        return make_world(name)
    from occdiff.sim.loaders import load_world

    w = load_world(name, plan=plan, resample=resample or "centre")  # type: ignore[arg-type]
    res = w.meta.get("resampling")
    if res:
        print(f"occdiff robot: {res['message']}", flush=True)
    return w


def run(args: argparse.Namespace) -> int:
    from occdiff.client.frontiers import FrontierConfig
    from occdiff.client.recordings import open_recording
    from occdiff.client.report import write_report
    from occdiff.client.robot import RobotConfig, RobotLoop
    from occdiff.client.scans import LidarSettings
    from occdiff.client.view import open_view
    from occdiff.shared.errors import ConfigError

    t0 = time.monotonic()
    zenoh, http = parse_servers(args.server)
    pacing, rate = _pacing(args)
    merge = ("pmm", "osmm") if args.merge == "both" else (args.merge,)
    cfg = RobotConfig(merge=merge, pmm_probability=args.pmm_probability, predict_every=args.predict_every,
                      robot_centric=not args.no_rc,
                      frontier_centric=not args.no_fc, rc_samples=args.rc_samples, fc_samples=args.fc_samples,
                      frontier=FrontierConfig(n_max=args.frontiers), steps=args.steps, sampler=args.sampler,
                      deadline_s=args.deadline_s, metrics_every=args.metrics_every, snapshots=args.snapshots,
                      drain_s=args.drain_s,
                      lidar=LidarSettings(columns=args.columns or 1024, spacing=args.spacing or 0.5),
                      max_poses=args.max_poses, pacing=pacing, rate=rate, cube_anchor_m=args.cube_anchor)
    _refuse_meaningless(args)
    world = None
    if args.world is not None or args.recording is None:
        world = _load_map(args.world or "env2", args.resample, plan=args.recording is None)
    truth = world if args.truth is None else _load_map(str(args.truth), args.resample, plan=False)
    if args.recording is not None:
        kw = {}
        bag_flags = {k: v for k, v in (("cloud_topic", args.cloud_topic), ("odom_topic", args.odom_topic),
                                       ("map_frame", args.map_frame)) if v is not None}
        if args.recording.is_dir() and ((args.recording / "poses.csv").is_file()
                                        or (args.recording / "poses.json").is_file()):
            if bag_flags:
                raise ConfigError(f"{args.recording} is a folder recording: --{next(iter(bag_flags)).replace('_', '-')} "
                                  "applies to bags only", field=next(iter(bag_flags)))
            if args.points_frame:
                kw["points_frame"] = args.points_frame
        else:
            if args.points_frame:
                raise ConfigError(f"--points-frame applies to folder recordings; {args.recording} is not one",
                                  field="points_frame")
            kw = bag_flags
        source = open_recording(args.recording, **kw)
    else:
        source = world
    view = open_view(args.view, command="occdiff robot", linger=True)
    client = None
    if zenoh or http:
        from occdiff.client.transports import ClientConfig, PredictionClient

        token = args.token if args.token is not None else os.environ.get("OCCDIFF_API_TOKEN") or None
        zcfg = args.zenoh_config if args.zenoh_config is not None else os.environ.get("OCCDIFF_ZENOH_CONFIG") or None
        client = PredictionClient(ClientConfig(robot_id=args.robot_id, zenoh=zenoh, http=http, token=token,
                                               deadline_s=args.deadline_s, zenoh_config=zcfg))
    try:
        with RobotLoop(source, client, cfg, truth=truth) as loop:
            view.attach(loop)
            loop.run(progress=not args.no_progress)
    finally:
        view.close()
        if client is not None:
            client.close()
    files = write_report(loop, args.out, title=f"occdiff robot: {loop.source.name}", pictures=not args.no_pictures,
                         wall_s=time.monotonic() - t0,
                         notes=[f"servers: Zenoh {list(zenoh) or '-'}, HTTP {list(http) or '-'}",
                                f"pacing: {_describe_pacing(loop.pacing_summary())}", view.describe()])
    if args.save_map:
        files["map"] = loop.primary.save(args.out / "map.npz")
        files["ply"] = loop.primary.export_ply(args.out / "map.ply")
    summary = loop.summary()
    final = summary["final"] or {}
    ex = final.get("explored", {})
    line = " ".join(f"{k} IoU {v['iou']:.3f}" for k, v in ex.items() if v.get("iou") is not None)
    print(f"occdiff robot: {len(loop.poses)} poses, predictions {loop.status}; {line}; report in {args.out}/",
          flush=True)
    view.linger()
    return _prediction_outcome(summary["predictions"])


def _describe_pacing(p: dict[str, object]) -> str:
    details = ", ".join(f"{k} {v}" for k, v in p.items() if k != "mode")
    return f"{p['mode']} ({details})" if details else str(p["mode"])


def _prediction_outcome(p: dict[str, object]) -> int:
    """1 (with the first failure's reason in full on stderr) when predictions were asked for and none
    merged; else 0."""
    submitted, ok = int(p["submitted"]), int(p["ok"])  # type: ignore[call-overload]
    if not submitted or ok:
        return 0
    first = p.get("first_failure")
    if isinstance(first, dict):
        why = f"the first ({first['request_id']}, pose {first['pose']}) failed with {first['code']}: {first['message']}"
    else:
        why = f"{p['unfinished']} were still unanswered at the end (raise --drain-s or --deadline-s)"
    print(f"occdiff robot: error: no prediction merged ({submitted} requested); {why}", file=sys.stderr, flush=True)
    return 1
