"""The online robot loop: its pure parts (scores, regions, config), runs without a server, the
report and ``occdiff robot``, and runs against a real ``occdiff serve`` on loopback (tiny model)
that is SIGKILLed mid-run and restarted."""

from __future__ import annotations

import json
import time
from itertools import cycle

import numpy as np
import pytest

from occdiff.cli import main as cli_main
from occdiff.client.frontiers import FrontierConfig
from occdiff.client.robot import RobotConfig, RobotLoop
from occdiff.client.robot_cli import parse_servers
from occdiff.client.scans import Frame, LidarSettings, SimulatedSource
from occdiff.client.scoring import RegionTracker, occupancy_scores
from occdiff.shared.errors import ConfigError, GeometryError

LIDAR = LidarSettings(columns=256)


@pytest.fixture(scope="module")
def world():
    from occdiff.sim.buildings import make_world

    return make_world("env2")


# ------------------------------------------------------------------------------------ pure parts

def test_occupancy_scores_counts_and_undefined_ratios():
    pred = np.array([1, 1, 0, 0, 1], dtype=bool)
    true = np.array([1, 0, 1, 0, 0], dtype=bool)
    s = occupancy_scores(pred, true)
    assert (s["tp"], s["predicted"], s["true"]) == (1, 3, 2)
    assert s["iou"] == pytest.approx(1 / 4) and s["precision"] == pytest.approx(1 / 3) and s["recall"] == 0.5
    assert s["f1"] == pytest.approx(2 * (1 / 3) * 0.5 / (1 / 3 + 0.5))
    region = np.array([0, 0, 0, 1, 0], dtype=bool)
    empty = occupancy_scores(pred, true, region)
    assert empty["iou"] is None and empty["precision"] is None and empty["recall"] is None and empty["f1"] is None


def test_region_tracker_is_the_union_of_its_boxes():
    rng = np.random.default_rng(3)
    tr = RegionTracker(margin=5, margin_z=1)
    boxes = []
    for _ in range(25):
        o = tuple(int(v) for v in rng.integers(-60, 60, size=3))
        shape = tuple(int(v) for v in rng.integers(1, 12, size=3))
        tr.add(o, shape)
        boxes.append((o, shape))
    (lo, shape) = tr.box
    ref = np.zeros(shape, dtype=bool)
    for (ix, iy, iz), (nz, nx, ny) in boxes:
        a = (iz - lo[2], ix - lo[0], iy - lo[1])
        assert min(a) >= 0 and a[0] + nz <= shape[0] and a[1] + nx <= shape[1] and a[2] + ny <= shape[2]
        ref[a[0]:a[0] + nz, a[1]:a[1] + nx, a[2]:a[2] + ny] = True
    np.testing.assert_array_equal(tr.mask, ref)
    assert tr.boxes == 25


@pytest.mark.parametrize(("kw", "field"), [
    ({"merge": ("pmm", "pmm")}, "merge"), ({"merge": ("bayes",)}, "merge"), ({"predict_every": -1}, "predict_every"),
    ({"rc_samples": 0}, "rc_samples"), ({"steps": 0}, "steps"), ({"sampler": "euler"}, "sampler"),
    ({"deadline_s": 0}, "deadline_s"), ({"max_rounds_in_flight": 0}, "max_rounds_in_flight"),
    ({"drain_s": -1}, "drain_s"), ({"max_poses": 0}, "max_poses"), ({"frontier": {}}, "frontier"),
    ({"pmm_probability": "calibrated"}, "pmm_probability"),
])
def test_robot_config_rejects_bad_values(kw, field):
    with pytest.raises(ConfigError) as exc:
        RobotConfig(**kw)
    assert exc.value.field == field


def test_bad_inputs_are_errors_of_the_tree():
    with pytest.raises(ConfigError, match="World or a ScanSource"):
        RobotLoop(object())
    with pytest.raises(GeometryError):
        Frame(0, 0.0, np.zeros((3, 2)), np.zeros(3), 0.0)
    with pytest.raises(GeometryError):
        Frame(0, 0.0, np.zeros((3, 3)), np.array([0.0, np.nan, 0.0]), 0.0)
    with pytest.raises(ConfigError):
        LidarSettings(columns=0)


def test_parse_servers():
    assert parse_servers(["tcp/127.0.0.1:7447,http://127.0.0.1:8000/"]) == (("tcp/127.0.0.1:7447",),
                                                                           ("http://127.0.0.1:8000",))
    assert parse_servers(["zenoh:tcp/10.0.0.1:7447", "https://x:1"]) == (("tcp/10.0.0.1:7447",), ("https://x:1",))
    assert parse_servers(["none"]) == ((), ())
    for bad in (None, ["ftp://x"], ["none,tcp/127.0.0.1:1"]):
        with pytest.raises(ConfigError):
            parse_servers(bad)


# ------------------------------------------------------------------------------------ without a server

def test_loop_without_a_server_maps_and_scores_the_sensor_map(world, tmp_path):
    from occdiff.client.report import write_report

    cfg = RobotConfig(merge=("pmm", "osmm"), metrics_every=2, snapshots=2, lidar=LIDAR, max_poses=6)
    with RobotLoop(world, None, cfg) as loop:
        summary = loop.run(progress=False)
    assert loop.status == "disabled" and summary["poses"] == 6
    assert all(m.scans == 6 for m in loop.maps.values())
    final = summary["final"]["explored"]
    assert final["bl"] == final["pmm"] == final["osmm"]  # no predictions: the merged maps are the sensor map
    assert 0.2 < final["bl"]["iou"] <= 1 and final["bl"]["precision"] > 0.9
    assert summary["final"]["explored_unobserved"]["bl"]["recall"] == 0.0  # the sensor adds nothing unseen
    assert [h["pose"] for h in loop.history] == [0, 2, 4, 5]
    assert summary["predictions"]["submitted"] == 0 and "frontier" not in summary["final"]
    assert {"insert", "insert_pmm", "insert_osmm", "source", "metrics", "total"} <= set(summary["timings_ms"])
    json.dumps(summary, allow_nan=False)
    files = write_report(loop, tmp_path / "report", title="t")
    for name in ("metrics", "timings", "predictions", "overview", "metrics_plot", "readme"):
        assert files[name].is_file() and files[name].stat().st_size > 0
    assert len(loop.snapshots) == 1  # only the end snapshot: no round ever merged
    assert files["snapshot-00"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    readme = files["readme"].read_text()
    assert "| explored | sensor only (BL) |" in readme and "snapshot-00.png" in readme
    metrics = json.loads(files["metrics"].read_text())
    assert metrics["config"]["merge"] == ["pmm", "osmm"] and metrics["final"]["explored"]["bl"]["tp"] > 0


@pytest.mark.parametrize("kind", ["folder", "ros1"])
def test_occdiff_robot_on_a_recording_without_a_server(world, tmp_path, capsys, kind):
    from bag_writers import write_bag, write_folder

    frames = list(SimulatedSource(world, LIDAR, max_frames=3))
    if kind == "folder":
        rec, extra = write_folder(tmp_path / "rec", frames), []
    else:
        rec = write_bag(tmp_path / "run.bag", frames, ros1=True, poses="tf")
        extra = ["--cloud-topic", "/points", "--map-frame", "odom"]
    out = tmp_path / "out"
    rc = cli_main(["robot", "--recording", str(rec), "--world", "env2", "--server", "none", "--out", str(out),
                   "--no-pictures", "--no-progress", "--metrics-every", "0", "--save-map", *extra])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["poses"] == 3 and m["status"] == "disabled" and m["final"]["explored"]["bl"]["iou"] > 0.2
    assert (out / "map.npz").is_file() and (out / "map.ply").is_file() and not (out / "overview.png").exists()
    assert "occdiff robot: 3 poses" in capsys.readouterr().out


def test_occdiff_robot_reports_bad_input(tmp_path, capsys):
    assert cli_main(["robot", "--recording", str(tmp_path / "nope"), "--server", "none", "--out",
                     str(tmp_path / "o")]) == 2
    assert "no recording at" in capsys.readouterr().err
    assert cli_main(["robot", "--server", "gopher://x", "--out", str(tmp_path / "o")]) == 2


# ------------------------------------------------------------------------------------ with a real server

@pytest.fixture(scope="module")
def server(tiny_model, tmp_path_factory):
    from occdiff.testing import free_port, start_test_server

    srv = start_test_server(tiny_model, http_port=free_port(), zenoh_endpoint=f"tcp/127.0.0.1:{free_port()}",
                            server_id="robot-it", extra_args=["--max-queue-samples", "32"],
                            log_dir=tmp_path_factory.mktemp("serve"))
    box = {"srv": srv}
    yield box
    if box["srv"].alive():
        box["srv"].kill()


def _drive(loop: RobotLoop, frames, until, timeout_s: float) -> int:
    """Process frames (pausing between them, like a robot moving) until ``until()`` or the timeout."""
    end = time.monotonic() + timeout_s
    n = 0
    while not until():
        assert time.monotonic() < end, f"timed out; status {loop.status}, events {loop.events[-4:]}"
        loop.process(next(frames))
        n += 1
        time.sleep(0.1)
    return n


@pytest.mark.integration
@pytest.mark.slow
def test_occdiff_robot_against_the_real_server(server, tmp_path):
    srv = server["srv"]
    out = tmp_path / "out"
    rc = cli_main(["robot", "--world", "env2", "--server", srv.zenoh_endpoint, "--server", srv.url,
                   "--out", str(out), "--max-poses", "6", "--columns", "256", "--steps", "2", "--rc-samples", "2",
                   "--fc-samples", "1", "--frontiers", "1", "--predict-every", "2", "--metrics-every", "3",
                   "--snapshots", "1", "--merge", "both", "--robot-id", "cli-robot", "--no-progress"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    p = m["predictions"]
    assert p["ok"] >= 2 and p["ok"] == p["submitted"] and p["by_kind"]["rc"]["ok"] >= 1
    assert m["model_id"] == "tiny-test" and m["status"] == "available"
    assert m["map"]["pmm"]["predicted_voxels"] > 0 and m["map"]["osmm"]["predicted_voxels"] > 0
    assert set(m["final"]["explored"]) == {"bl", "pmm", "osmm"} and "frontier" in m["final"]
    assert (out / "snapshot-00.png").is_file() and (out / "overview.png").is_file()
    preds = json.loads((out / "predictions.json").read_text())
    assert all(r["ok"] and r["merged_voxels"]["pmm"] > 0 for r in preds)


@pytest.mark.integration
@pytest.mark.slow
def test_server_killed_mid_run_then_restarted(world, server):
    """Mapping never stops; predictions go unavailable when the server dies and resume when it is back."""
    from occdiff.client.transports import ClientConfig, PredictionClient

    srv = server["srv"]
    frames = cycle(list(SimulatedSource(world, LIDAR, max_frames=12)))
    cfg = RobotConfig(predict_every=1, rc_samples=2, fc_samples=1, frontier=FrontierConfig(n_max=1), steps=2,
                      deadline_s=3.0, metrics_every=0, snapshots=0, lidar=LIDAR)
    ccfg = ClientConfig(robot_id="kill-robot", zenoh=(srv.zenoh_endpoint,), http=(srv.url,), deadline_s=3.0,
                        suspend_s=0.5)
    with PredictionClient(ccfg) as client, RobotLoop(world, client, cfg) as loop:
        n = _drive(loop, frames, lambda: loop.status == "available", 60)
        merged_before = [r for r in loop.predictions.values() if r.ok]
        assert merged_before and merged_before[0].merged_voxels["pmm"] > 0

        srv.kill()
        kill_pose = loop._pose
        n += _drive(loop, frames, lambda: loop.status == "unavailable", 30)
        # keep mapping a while with the server gone
        n += _drive(loop, frames, lambda: loop._pose >= kill_pose + 8 and loop.status == "unavailable", 30)
        failed = [r for r in loop.predictions.values() if r.ok is False]
        assert failed and {r.error for r in failed} <= {"no_server", "deadline_exceeded", "transport"}
        assert loop.primary.scans == n  # every scan was mapped, server or not

        server["srv"] = srv = srv.restart()
        restart_pose = loop._pose
        n += _drive(loop, frames, lambda: any(r.ok and r.submitted_pose > restart_pose
                                              for r in loop.predictions.values()), 90)
        assert loop.status == "available" and loop.primary.scans == n
        statuses = [e["status"] for e in loop.events]
        first_ok = statuses.index("available")
        down = statuses.index("unavailable", first_ok)
        assert "available" in statuses[down:]
        summary = loop.summary()
        assert summary["predictions"]["ok"] > len(merged_before) and sum(summary["predictions"]["failed"].values())
        json.dumps(summary, allow_nan=False)


@pytest.mark.slow
@pytest.mark.integration
def test_a_shed_round_holds_the_next_one_for_retry_after(world):
    """Against a server (Zenoh echo fake) that sheds everything with Retry-After 1.5 s, the loop keeps
    mapping and sends no round until the wait is over."""
    import zenoh
    from transport_fakes import GEOMETRY, EchoServer, free_port, router_config

    from occdiff.client.transports import ClientConfig, PredictionClient
    from occdiff.shared.protocol import ErrorReply

    def shed(req):
        return ErrorReply("overloaded", "queue full", request_id=req.request_id, robot_id=req.robot_id,
                          retry_after_s=1.5)

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    frames = cycle(list(SimulatedSource(world, LIDAR, max_frames=6)))
    cfg = RobotConfig(predict_every=1, frontier_centric=False, rc_samples=1, metrics_every=0, snapshots=0,
                      lidar=LIDAR)
    with zenoh.open(router_config(port)), EchoServer(endpoint, "s1", behavior=shed,
                                                      model={"model_id": "echo", "geometry": GEOMETRY.to_dict()}):
        ccfg = ClientConfig(robot_id="held-robot", zenoh=(endpoint,), deadline_s=5.0, max_attempts=1)
        with PredictionClient(ccfg) as client, RobotLoop(world, client, cfg) as loop:
            _drive(loop, frames, lambda: loop.counts["failed_overloaded"] >= 1, 30)
            shed_at = time.monotonic()
            _drive(loop, frames, lambda: time.monotonic() - shed_at > 1.0, 30)
            assert loop.counts["rounds"] == 1 and loop.counts["rounds_deferred_overloaded"] >= 5
            _drive(loop, frames, lambda: loop.counts["rounds"] == 2, 30)  # sent again once the wait is over
            assert time.monotonic() - shed_at >= 1.3
    assert loop.primary.scans > 10  # mapping never paused


# ------------------------------------------------------------------------------------ the server's limits

def test_split_samples_keeps_every_request_within_the_limit():
    from occdiff.client.robot import split_samples

    assert split_samples(3, None) == [3] and split_samples(3, 3) == [3] and split_samples(1, 2) == [1]
    assert split_samples(3, 2) == [2, 1] and split_samples(5, 2) == [2, 2, 1] and split_samples(7, 3) == [3, 2, 2]
    for n in range(1, 12):
        for m in range(1, 6):
            parts = split_samples(n, m)
            assert sum(parts) == n and max(parts) <= m and max(parts) - min(parts) <= 1


def _limited_server(max_samples: int, max_queue: int):
    """A Zenoh echo server's behaviour that refuses more than ``max_samples`` per request (as the real
    service does) and records the most samples it held at once."""
    import threading

    from transport_fakes import echo_response

    from occdiff.shared.protocol import ErrorReply

    lock = threading.Lock()
    state = {"in_flight": 0, "peak": 0, "sizes": []}

    def behave(req):
        if req.n_samples > max_samples:
            return ErrorReply("bad_value", f"field 'n_samples' = {req.n_samples} exceeds this server's maximum of "
                              f"{max_samples} samples per request", field="n_samples", request_id=req.request_id,
                              robot_id=req.robot_id)
        with lock:
            state["in_flight"] += req.n_samples
            state["peak"] = max(state["peak"], state["in_flight"])
            state["sizes"].append(req.n_samples)
        time.sleep(0.05)
        with lock:
            state["in_flight"] -= req.n_samples
        return echo_response(req)

    return behave, state


@pytest.mark.integration
def test_the_loop_keeps_to_the_servers_samples_per_request_and_queue(world):
    """Against a server that takes 2 samples per request and queues 2 (``--max-batch-samples 2``), a
    round of 3-sample cubes goes out as 2 + 1 sample requests, never more than 2 samples in flight,
    and every cube gets all its samples merged."""
    import zenoh
    from transport_fakes import GEOMETRY, EchoServer, free_port, router_config

    from occdiff.client.transports import ClientConfig, PredictionClient

    behave, state = _limited_server(2, 2)
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    frames = cycle(list(SimulatedSource(world, LIDAR, max_frames=6)))
    cfg = RobotConfig(predict_every=1, rc_samples=3, fc_samples=3, frontier=FrontierConfig(n_max=2), metrics_every=0,
                      snapshots=0, lidar=LIDAR)
    model = {"model_id": "echo", "geometry": GEOMETRY.to_dict(), "max_samples": 2, "max_queue_samples": 2}
    with zenoh.open(router_config(port)), EchoServer(endpoint, "s1", behavior=behave, model=model):
        ccfg = ClientConfig(robot_id="limited-robot", zenoh=(endpoint,), deadline_s=5.0, max_attempts=1)
        with PredictionClient(ccfg) as client, RobotLoop(world, client, cfg) as loop:
            _drive(loop, frames, lambda: loop.counts["rounds"] >= 3, 30)  # one round at a time: 0 and 1 are done
            summary = loop.summary()
    p = summary["predictions"]
    assert p["failed"] == {} and p["server_limits"] == {"max_samples": 2, "max_queue_samples": 2}
    done = [r for r in loop.predictions.values() if r.round < 2]
    assert done and all(r.ok for r in done)
    assert set(state["sizes"]) == {1, 2} and state["peak"] <= 2
    per_cube = {}
    for r in done:
        per_cube[(r.round, r.kind, r.origin)] = per_cube.get((r.round, r.kind, r.origin), 0) + r.n_samples
    assert set(per_cube.values()) == {3} and len(per_cube) >= 4


@pytest.mark.integration
def test_a_run_where_every_prediction_fails_exits_1_with_the_whole_reason(tmp_path, capsys):
    import zenoh
    from transport_fakes import GEOMETRY, EchoServer, free_port, router_config

    from occdiff.shared.protocol import ErrorReply

    reason = ("field 'steps' = 31 exceeds this model's maximum of 30; " + "a long explanation that goes on " * 6
              + "and ends here")

    def refuse(req):
        return ErrorReply("bad_value", reason, field="steps", request_id=req.request_id, robot_id=req.robot_id)

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with zenoh.open(router_config(port)), EchoServer(endpoint, "s1", behavior=refuse,
                                                      model={"model_id": "echo", "geometry": GEOMETRY.to_dict()}):
        rc = cli_main(["robot", "--world", "env2", "--server", endpoint, "--out", str(tmp_path / "out"),
                       "--max-poses", "4", "--columns", "256", "--predict-every", "1", "--no-fc", "--metrics-every",
                       "0", "--snapshots", "0", "--no-pictures", "--no-progress", "--drain-s", "5"])
    err = capsys.readouterr().err
    assert rc == 1
    assert "no prediction merged" in err and f"bad_value: {reason}" in err
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["predictions"]["ok"] == 0 and m["predictions"]["first_failure"]["message"] == reason
    assert reason in (tmp_path / "out" / "README.md").read_text()


@pytest.fixture(scope="module")
def small_batch_server(tiny_model, tmp_path_factory):
    """2 samples per batch and per request (a queue of 2), a 4.5 s latency budget: the setting every
    default robot request once failed against (``bad_value``: 3 samples asked for)."""
    from occdiff.testing import free_port, start_test_server

    with start_test_server(tiny_model, http_port=free_port(), zenoh_endpoint=f"tcp/127.0.0.1:{free_port()}",
                           server_id="robot-b2", extra_args=["--max-batch-samples", "2", "--max-queue-samples", "2",
                                       "--latency-budget-s", "4.5"],
                           log_dir=tmp_path_factory.mktemp("serve-b2")) as srv:
        yield srv


@pytest.mark.integration
@pytest.mark.slow
def test_a_default_robot_keeps_to_a_server_of_two_samples_per_request(small_batch_server, tmp_path):
    srv = small_batch_server
    out = tmp_path / "out"
    rc = cli_main(["robot", "--world", "env2", "--server", srv.zenoh_endpoint, "--server", srv.url, "--out", str(out),
                   "--max-poses", "6", "--columns", "256", "--steps", "2", "--predict-every", "2", "--metrics-every",
                   "0", "--snapshots", "0", "--no-pictures", "--no-progress"])
    assert rc == 0
    p = json.loads((out / "metrics.json").read_text())["predictions"]
    assert p["failed"] == {} and p["ok"] == p["submitted"] > 0 and p["unfinished"] == 0
    assert p["server_limits"] == {"max_samples": 2, "max_queue_samples": 2}
    preds = json.loads((out / "predictions.json").read_text())
    assert {r["n_samples"] for r in preds} == {1, 2}  # each 3-sample cube as 2 + 1


# ------------------------------------------------------------------------------------ pacing

class _Frames:
    """A recording-like source: given frames, restamped ``dt`` seconds apart."""

    def __init__(self, frames, dt: float, name: str = "rec") -> None:
        self.frames = [Frame(i, i * dt, f.points, f.origin, f.yaw) for i, f in enumerate(frames)]
        self.name = name

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self):
        return iter(self.frames)


@pytest.fixture(scope="module")
def sim_frames(world):
    return list(SimulatedSource(world, LIDAR, max_frames=6))


def test_realtime_pacing_follows_the_recordings_stamps(sim_frames):
    src = _Frames(sim_frames[:5], dt=0.3)
    cfg = RobotConfig(pacing="realtime", rate=2.0, metrics_every=0, snapshots=0)
    t = time.monotonic()
    with RobotLoop(src, None, cfg) as loop:
        summary = loop.run(progress=False)
    took = time.monotonic() - t
    assert took >= 4 * 0.3 / 2 - 0.02  # the last frame is due 1.2 s of stamps after the first, at 2x
    assert summary["pacing"]["mode"] == "realtime" and summary["pacing"]["rate"] == 2.0
    assert summary["pacing"]["poses_late"] == 0
    with RobotLoop(_Frames(sim_frames[:3], dt=0.0), None, RobotConfig(metrics_every=0, snapshots=0)) as loop:
        assert loop.run(progress=False)["pacing"] == {"mode": "unpaced"}


@pytest.mark.parametrize(("kw", "field"), [({"pacing": "fast"}, "pacing"), ({"rate": 2.0}, "rate"),
                                           ({"pacing": "realtime", "rate": 0}, "rate"),
                                           ({"pacing": "realtime", "pace_s": 0.5}, "pace_s")])
def test_pacing_settings_that_cannot_mean_what_they_say_are_refused(kw, field):
    with pytest.raises(ConfigError) as exc:
        RobotConfig(**kw)
    assert exc.value.field == field


@pytest.mark.slow
@pytest.mark.integration
def test_lockstep_sends_every_due_round_where_unpaced_skips_some(sim_frames):
    """Against a server that takes 0.25 s per request: unpaced, rounds due while one is in flight are
    skipped; in lockstep every pose's round goes out and is merged before the next scan."""
    import zenoh
    from transport_fakes import GEOMETRY, EchoServer, free_port, router_config

    from occdiff.client.transports import ClientConfig, PredictionClient

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    results = {}
    with zenoh.open(router_config(port)), EchoServer(endpoint, "s1", delay_s=0.25,
                                                      model={"model_id": "echo", "geometry": GEOMETRY.to_dict()}):
        for pacing in ("unpaced", "lockstep"):
            cfg = RobotConfig(predict_every=1, frontier_centric=False, rc_samples=1, metrics_every=0, snapshots=0,
                              pacing=pacing, drain_s=5.0)
            ccfg = ClientConfig(robot_id=f"{pacing}-robot", zenoh=(endpoint,), deadline_s=5.0)
            with PredictionClient(ccfg) as client, RobotLoop(_Frames(sim_frames, dt=0.0), client, cfg) as loop:
                results[pacing] = loop.run(progress=False)
    lock = results["lockstep"]
    assert lock["pacing"]["mode"] == "lockstep" and lock["pacing"]["waited_s"] >= 6 * 0.25
    assert lock["predictions"]["rounds"] == 6 and lock["predictions"]["ok"] == 6
    assert lock["predictions"]["rounds_deferred_busy"] == 0
    assert [r.submitted_pose for r in loop.predictions.values()] == [0, 1, 2, 3, 4, 5]
    assert all(r.merged_pose == r.submitted_pose for r in loop.predictions.values())
    free = results["unpaced"]
    assert free["pacing"] == {"mode": "unpaced"} and free["predictions"]["rounds"] < 6


def test_occdiff_robot_pacing_flags(world, tmp_path, capsys):
    from bag_writers import write_folder

    rec = write_folder(tmp_path / "rec", list(SimulatedSource(world, LIDAR, max_frames=2)))
    base = ["robot", "--recording", str(rec), "--world", "env2", "--server", "none", "--no-pictures", "--no-progress",
            "--metrics-every", "0"]
    assert cli_main([*base, "--out", str(tmp_path / "a")]) == 0
    assert json.loads((tmp_path / "a" / "metrics.json").read_text())["pacing"]["mode"] == "lockstep"
    assert "pacing: lockstep" in (tmp_path / "a" / "README.md").read_text()
    assert cli_main([*base, "--out", str(tmp_path / "b"), "--rate", "50"]) == 0
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["pacing"]["mode"] == "realtime"
    capsys.readouterr()
    assert cli_main([*base, "--out", str(tmp_path / "c"), "--rate", "2", "--lockstep"]) == 2
    assert "--rate paces by the timestamps" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ real maps

def _write_bt(world, path, *, resolution: float = 0.1, free_height_m: float = 2.0):
    """``world`` as an OctoMap .bt of ``resolution`` m cells: its occupied voxels, and free leaves only above
    the navigable plan up to ``free_height_m`` (below the floor and behind walls the file knows nothing)."""
    import pyoctomap

    vs = world.voxel_size
    occ = (world.occupied_voxels().astype(np.float64) + 0.5) * vs
    cells = np.argwhere(world.free_2d) + np.asarray(world.lo[:2])
    ks = np.arange(int(round(world.floor_z / vs)), int(round((world.floor_z + free_height_m) / vs)))
    free = np.concatenate([np.column_stack([cells, np.full(len(cells), k)]) for k in ks])
    free = free[~world.occupied(free)]
    tree = pyoctomap.OcTree(resolution)
    tree.updateNodes((free.astype(np.float64) + 0.5) * vs, -2.0, True)
    tree.updateNodes(occ, 2.0, True)
    tree.updateInnerOccupancy()
    assert tree.writeBinary(str(path))
    return path


@pytest.mark.slow
def test_occdiff_robot_drives_a_tour_planned_on_a_bt_map(world, tmp_path, capsys):
    pytest.importorskip("pyoctomap")
    bt = _write_bt(world, tmp_path / "building.bt")
    out = tmp_path / "out"
    rc = cli_main(["robot", "--world", str(bt), "--server", "none", "--out", str(out), "--max-poses", "4",
                   "--columns", "256", "--metrics-every", "0", "--snapshots", "0", "--no-pictures", "--no-progress"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["source"] == "building.bt" and m["poses"] == 4
    ex = m["final"]["explored"]["bl"]
    assert ex["iou"] > 0.2 and ex["precision"] > 0.9
    # the file's free leaves are the only free truth: below the floor and behind walls is unknown, not scored
    assert m["final"]["truth_unknown_voxels"]["explored"] > 0
    assert "OctoMap read on its own 0.1 m grid" in capsys.readouterr().out


def test_unknown_truth_is_scored_as_neither(world):
    """With a truth that knows only its occupied voxels, nothing the map holds can be a false positive."""
    import dataclasses

    from occdiff.sim.world import ChunkedGrid, World

    shape = tuple(h - lo for lo, h in zip(world.lo, world.hi, strict=True))
    nothing_free = World.from_grid("none", ChunkedGrid(world.lo, shape))
    truth = dataclasses.replace(world, free=nothing_free)
    cfg = RobotConfig(metrics_every=0, snapshots=0, lidar=LIDAR, max_poses=3)
    scores = {}
    for name, t in (("known", world), ("occupied only", truth)):
        with RobotLoop(world, None, cfg, truth=t) as loop:
            scores[name] = loop.run(progress=False)["final"]
    assert scores["known"]["explored"]["bl"]["precision"] < 1.0
    assert scores["occupied only"]["explored"]["bl"]["precision"] == 1.0
    assert scores["occupied only"]["explored"]["bl"]["recall"] == scores["known"]["explored"]["bl"]["recall"]
    # the procedural world's truth is unknown only in the layer under the floor's surface
    assert 0 < scores["known"]["truth_unknown_voxels"]["explored"] < scores["occupied only"]["truth_unknown_voxels"]["explored"]


@pytest.mark.parametrize(("argv", "says"), [
    (["--truth", "x.bt"], "--truth scores a recording and needs --recording"),
    (["--resample", "any"], "--resample says how an OctoMap"),
    (["--cloud-topic", "/points"], "--cloud-topic describes a recording"),
    (["--points-frame", "map"], "--points-frame describes a recording"),
    (["--world", "nowhere.bt"], "no such map file"),
])
def test_occdiff_robot_refuses_what_cannot_mean_what_it_says(tmp_path, capsys, argv, says):
    assert cli_main(["robot", "--server", "none", "--out", str(tmp_path / "o"), *argv]) == 2
    assert says in capsys.readouterr().err


def test_occdiff_robot_refuses_simulation_flags_with_a_recording(world, tmp_path, capsys):
    from bag_writers import write_folder

    rec = write_folder(tmp_path / "rec", list(SimulatedSource(world, LIDAR, max_frames=1)))
    for argv, says in ((["--columns", "256"], "--columns sets the simulated robot"),
                       (["--cloud-topic", "/points"], "--cloud-topic applies to bags only")):
        assert cli_main(["robot", "--recording", str(rec), "--server", "none", "--out", str(tmp_path / "o"),
                         *argv]) == 2
        assert says in capsys.readouterr().err


def test_floor_below_finds_the_floor_layer():
    from occdiff.client.robot import floor_below
    from occdiff.shared.cube import FREE, OCCUPIED

    box = np.full((20, 30, 30), FREE, dtype=np.uint8)
    box[:, 0, :] = OCCUPIED  # a wall fills every layer alike
    assert floor_below(box) is None
    box[6, 5:25, 5:25] = OCCUPIED
    assert floor_below(box) == 6


@pytest.mark.integration
@pytest.mark.parametrize(("mount", "warned"), [(1.4, True), pytest.param(1.0, False, marks=pytest.mark.slow)])
def test_a_sensor_outside_the_trained_heights_warns_once_with_numbers(world, caplog, mount, warned):
    import logging

    import zenoh
    from transport_fakes import GEOMETRY, EchoServer, free_port, router_config

    from occdiff.client.transports import ClientConfig, PredictionClient

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    lidar = LidarSettings(columns=256, mount_height=mount)
    frames = cycle(list(SimulatedSource(world, lidar, max_frames=8)))
    cfg = RobotConfig(predict_every=1, frontier_centric=False, rc_samples=1, metrics_every=0, snapshots=0, lidar=lidar)
    model = {"model_id": "echo", "geometry": GEOMETRY.to_dict(), "training_ranges": {"sensor_height_m": [0.9, 1.1]}}
    caplog.set_level(logging.WARNING, logger="occdiff.client.robot")
    with zenoh.open(router_config(port)), EchoServer(endpoint, "s1", model=model):
        ccfg = ClientConfig(robot_id="tall-robot", zenoh=(endpoint,), deadline_s=5.0)
        with PredictionClient(ccfg) as client, RobotLoop(world, client, cfg) as loop:
            _drive(loop, frames, lambda: loop.counts["rounds"] >= 6, 30)
    h = loop.summary()["sensor_height"]
    assert h is not None and h["trained_m"] == [0.9, 1.1] and h["estimate_m"] == pytest.approx(mount, abs=0.051)
    warnings = [r.getMessage() for r in caplog.records if "above the floor" in r.getMessage()]
    assert h["warned"] is warned and len(warnings) == (1 if warned else 0)
    if warned:
        assert f"{mount:.2f} m above the floor" in warnings[0] and "0.90-1.10 m" in warnings[0]


@pytest.mark.integration
@pytest.mark.parametrize(("mount", "anchor"), [(1.5, 1.0), pytest.param(0.5, 1.0, marks=pytest.mark.slow),
                                             pytest.param(1.5, None, marks=pytest.mark.slow)])
def test_cubes_are_cut_from_the_floor_whatever_the_sensor_height(world, mount, anchor):
    """``cube_anchor_m``: once the map shows the floor, every RC cube's bottom lies ``anchor`` metres (less
    ``z_below``) above the floor's surface, for a sensor mounted at 0.5 m or 1.5 m alike; None: below the sensor."""
    import zenoh
    from transport_fakes import GEOMETRY, EchoServer, free_port, router_config

    from occdiff.client.transports import ClientConfig, PredictionClient

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    lidar = LidarSettings(columns=256, mount_height=mount)
    frames = cycle(list(SimulatedSource(world, lidar, max_frames=8)))
    cfg = RobotConfig(predict_every=1, frontier_centric=False, rc_samples=1, metrics_every=0, snapshots=0, lidar=lidar,
                      cube_anchor_m=anchor)
    with zenoh.open(router_config(port)), EchoServer(endpoint, "s1", model={"model_id": "echo",
                                                                            "geometry": GEOMETRY.to_dict()}):
        ccfg = ClientConfig(robot_id="anchored-robot", zenoh=(endpoint,), deadline_s=5.0)
        with PredictionClient(ccfg) as client, RobotLoop(world, client, cfg) as loop:
            _drive(loop, frames, lambda: loop.counts["rounds"] >= 4, 30)
    vs = GEOMETRY.voxel_size
    sensor_z = world.floor_z + mount
    want = (world.floor_z + anchor if anchor is not None else sensor_z) - GEOMETRY.z_below
    zs = [r.origin[2] * vs for r in loop.predictions.values() if r.kind == "rc"]
    assert len(zs) >= 4
    assert zs[-1] == pytest.approx(want, abs=vs / 2 + 1e-9)  # the last rounds see the floor
    if anchor is not None:
        assert abs(zs[-1] - (sensor_z - GEOMETRY.z_below)) > 0.3  # not where the sensor would put it


def test_cube_anchor_is_checked():
    with pytest.raises(ConfigError, match="cube_anchor_m must lie in"):
        RobotConfig(cube_anchor_m=0.0)
    with pytest.raises(ConfigError, match="cube_anchor_m"):
        RobotConfig(cube_anchor_m="1")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="cube_anchor_m"):
        RobotConfig(cube_anchor_m=True)  # a bool is not a height
    assert RobotConfig().cube_anchor_m == 1.0 and RobotConfig(cube_anchor_m=None).cube_anchor_m is None


@pytest.mark.integration
@pytest.mark.slow
def test_pmm_with_the_servers_probability_cube(world, server):
    """--pmm-probability model against the real server: it advertises the cube, the loop asks for it and
    merges each prediction into the PMM map as one update with the cube as P(m|d)."""
    from occdiff.client.transports import ClientConfig, PredictionClient

    srv = server["srv"]
    frames = cycle(list(SimulatedSource(world, LIDAR, max_frames=8)))
    cfg = RobotConfig(merge=("pmm", "osmm"), pmm_probability="model", predict_every=1, rc_samples=2,
                      fc_samples=1, frontier=FrontierConfig(n_max=1), steps=2, deadline_s=10.0, metrics_every=0,
                      snapshots=0, lidar=LIDAR)
    ccfg = ClientConfig(robot_id="prob-robot", zenoh=(srv.zenoh_endpoint,), http=(srv.url,), deadline_s=10.0)
    with PredictionClient(ccfg) as client, RobotLoop(world, client, cfg) as loop:
        seen: dict[str, list] = {"pmm": [], "osmm": []}
        for name, m in loop.maps.items():
            def spy(*a, _merge=m.merge, _name=name, **kw):
                seen[_name].append(kw.get("probability"))
                return _merge(*a, **kw)
            m.merge = spy
        _drive(loop, frames, lambda: any(r.ok for r in loop.predictions.values()), 90)
        assert loop.serves_probability
        assert seen["osmm"] and all(p is None for p in seen["osmm"])
        probs = seen["pmm"]
        assert probs and all(p is not None and p.shape == loop.geometry.shape for p in probs)
        assert all(0.0 <= p.min() and p.max() <= 1.0 for p in probs)
        ok = [r for r in loop.predictions.values() if r.ok]
        assert ok[0].merged_voxels["pmm"] > 0


@pytest.mark.integration
@pytest.mark.slow
def test_a_calibrated_card_reaches_the_robot_through_a_real_server(tmp_path, world):
    """A card with calibration maps behind a real ``occdiff serve``: ``GET /v1/model`` carries the maps (not
    the fit record), the probability cube it serves is calibrated (a constant map gives a constant cube on
    unobserved voxels; a cube with no free voxel takes the occupied-only map), and a robot merging by
    frequency passes the samples' fraction through its map (its cubes have free voxels: the general one)."""
    import httpx

    from occdiff.client.mapping.merge import sample_frequency
    from occdiff.client.transports import ClientConfig, PredictionClient
    from occdiff.shared.calibration import CalibrationMap
    from occdiff.shared.cube import FREE, UNKNOWN, CubeGeometry
    from occdiff.shared.protocol import PredictRequest, PredictResponse, decode, encode
    from occdiff.testing import free_port, save_untrained_model, start_test_server

    flat = {"x": [0.0, 1.0], "y": [0.3, 0.3]}  # every probability -> 0.3
    freq = {"x": [0.0, 0.5, 1.0], "y": [0.1, 0.2, 0.9]}
    regime = {"probability": {"x": [0.0, 1.0], "y": [0.6, 0.6]}, "frequency": {"x": [0.0, 1.0], "y": [0.0, 0.5]}}
    model = save_untrained_model(tmp_path / "cal", model_id="tiny-cal", default_steps=2,
                                 calibration={"probability": flat, "frequency": freq, "occupied_only": regime,
                                              "fit": {"cubes": 1}})
    srv = start_test_server(model, http_port=free_port(), zenoh_endpoint=f"tcp/127.0.0.1:{free_port()}",
                            server_id="cal-it", log_dir=tmp_path / "serve")
    try:
        info = httpx.get(f"{srv.url}/v1/model", timeout=10).json()
        assert info["calibration"] == {"probability": flat, "frequency": freq, "occupied_only": regime}
        assert info["probability"] is True
        geo = CubeGeometry.from_dict(info["geometry"])
        cube = np.zeros(geo.shape, np.uint8)  # all unknown: no free voxel, the occupied-only regime
        with_free = cube.copy()
        with_free[0, 0, 0] = FREE
        for rid, sent, want in (("r1", cube, 0.6), ("r2", with_free, 0.3)):
            req = PredictRequest.from_cube(sent, request_id=rid, robot_id="cal", geometry=geo, origin=(0, 0, 0),
                                           n_samples=2, probability=True)
            reply = httpx.post(f"{srv.url}/v1/predict", content=encode(req), timeout=30,
                               headers={"content-type": "application/x-msgpack"})
            resp = decode(reply.content)
            assert isinstance(resp, PredictResponse)
            got = resp.probability_cube()
            assert np.allclose(got[sent == UNKNOWN], want, atol=1 / 255), rid

        lidar = LidarSettings(columns=256)
        frames = cycle(list(SimulatedSource(world, lidar, max_frames=6)))
        cfg = RobotConfig(pmm_probability="frequency", predict_every=1, frontier_centric=False, rc_samples=2,
                          steps=2, metrics_every=0, snapshots=0, lidar=lidar)
        ccfg = ClientConfig(robot_id="cal-robot", zenoh=(srv.zenoh_endpoint,), http=(srv.url,), deadline_s=20.0)
        with PredictionClient(ccfg) as client, RobotLoop(world, client, cfg) as loop:
            seen: list = []
            m = loop.maps["pmm"]

            def spy(*a, _merge=m.merge, **kw):
                seen.append((a[2], kw.get("probability")))
                return _merge(*a, **kw)
            m.merge = spy
            _drive(loop, frames, lambda: bool(seen), 60)
        assert loop.frequency_calibration is not None and loop.frequency_calibration.y == (0.1, 0.2, 0.9)
        assert loop.frequency_calibration_occupied_only == CalibrationMap.from_dict(regime["frequency"])
        assert not any(r.occupied_only for r in loop.predictions.values())
        samples, prob = seen[0]
        assert np.allclose(prob, np.interp(sample_frequency(samples), freq["x"], freq["y"]), atol=1e-6)
    finally:
        srv.kill()


def test_the_robot_reads_the_servers_frequency_maps_and_drops_one_that_does_not_parse(caplog):
    from occdiff.client.robot import _frequency_maps
    from occdiff.shared.calibration import CalibrationMap

    good = {"x": [0.0, 1.0], "y": [0.1, 0.9]}
    assert _frequency_maps(None) == (None, None) and _frequency_maps({}) == (None, None)
    general, regime = _frequency_maps({"frequency": good, "occupied_only": {"frequency": {"x": [0.0, 1.0],
                                                                                          "y": [0.0, 0.5]}}})
    assert general == CalibrationMap.from_dict(good) and regime is not None and regime.y == (0.0, 0.5)
    general, regime = _frequency_maps({"frequency": good, "occupied_only": {"frequency": {"x": [1.0, 0.0],
                                                                                          "y": [0.0, 0.5]}}})
    assert general is not None and regime is None
    assert "frequency calibration (occupied_only) is unusable" in caplog.text
