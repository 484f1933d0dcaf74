"""The live 3D view (``--view``): its pure mapping of the map onto layers and frames, and the real
thing: an ``occdiff robot`` run against a real ``occdiff serve`` (tiny model) writing a ``.rrd``
headless, read back with rerun's own reader; a served view bound to loopback; a missing SDK."""

from __future__ import annotations

import importlib.util
import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from collections import defaultdict

import numpy as np
import pytest

from occdiff.cli import main as cli_main
from occdiff.client.mapping import OccupancyMap
from occdiff.client.mapping.synthetic import box_room
from occdiff.client.view import NullView, ViewSpec, open_view, parse_view
from occdiff.client.view.frames import FrameBuilder, LiveView, ViewFrame
from occdiff.client.view.layers import cube_boxes, map_layers, observed_colors, predicted_colors, thin
from occdiff.shared.cube import DEFAULT_GEOMETRY
from occdiff.shared.errors import ConfigError

ORIGIN = np.array([4.3, 3.6, 1.0])


# ------------------------------------------------------------------------------------ --view values

def test_parse_view():
    assert parse_view("rerun") == ViewSpec("spawn")
    assert parse_view("rerun:9999") == ViewSpec("spawn", grpc_port=9999)
    assert parse_view("rerun+save:out/run.rrd").path is not None
    assert str(parse_view("rerun+save:out/run.rrd").path) == "out/run.rrd"
    assert parse_view("rerun+serve") == ViewSpec("serve", web_port=9090, grpc_port=9876)
    assert parse_view("rerun+serve:8000") == ViewSpec("serve", web_port=8000, grpc_port=9876)
    assert parse_view("rerun+serve:0:0") == ViewSpec("serve", web_port=0, grpc_port=0)
    for bad in ("rerun+save:run.txt", "rerun+save:", "rerun+serve:http", "rerun+serve:1:2:3", "rerun+serve:70000",
                "rerun+serve:9000:9000", "foxglove", "rerun+spawn", "rerun:x", "rerun:", "rerun:0"):
        with pytest.raises(ConfigError) as exc:
            parse_view(bad)
        assert exc.value.field == "view", bad


# ------------------------------------------------------------------------------------ pure mapping

def test_colours_shade_by_height_and_probability():
    g = observed_colors([0.0, 1.0, 2.0])
    assert g.dtype == np.uint8 and g.shape == (3, 3)
    assert (g[:, 1] > g[:, 0]).all() and (g[:, 1] > g[:, 2]).all()  # green
    assert g[0].sum() < g[1].sum() < g[2].sum()  # darker low, lighter high
    r = predicted_colors([0.5, 0.75, 1.0], threshold=0.5)
    assert (r[:, 0] > r[:, 1]).all() and (r[:, 0] > r[:, 2]).all()  # red
    assert r[0].sum() > r[1].sum() > r[2].sum()  # deeper with probability
    assert np.array_equal(predicted_colors([1.7]), predicted_colors([1.0]))  # clipped
    assert observed_colors([]).shape == (0, 3)


def test_thin_spreads_evenly_and_keeps_the_ends():
    assert thin(10, 10) is None
    idx = thin(1000, 7)
    assert idx is not None and len(idx) == 7 and idx[0] == 0 and idx[-1] == 999
    assert np.all(np.diff(idx) >= 166)
    with pytest.raises(ValueError):
        thin(3, 0)


def test_cube_boxes_in_metres():
    b = cube_boxes([((10, -20, 3), (16, 32, 48), "rc"), ((0, 0, 0), (8, 8, 8), "fc")], 0.1)
    np.testing.assert_allclose(b.mins, [[1.0, -2.0, 0.3], [0, 0, 0]])
    np.testing.assert_allclose(b.sizes, [[3.2, 4.8, 1.6], [0.8, 0.8, 0.8]])  # (nx, ny, nz) * res
    assert b.labels == ["rc", "fc"] and tuple(b.colors[0]) != tuple(b.colors[1])
    assert cube_boxes([], 0.1).mins.shape == (0, 3)


@pytest.fixture(scope="module")
def merged_room():
    m = OccupancyMap(0.1)
    m.insert_scan(box_room().scan(ORIGIN, n_beams=32, n_azimuth=512, noise_m=0.01), ORIGIN, max_range=7.0)
    cube, origin = m.extract_cube(ORIGIN, DEFAULT_GEOMETRY)
    rng = np.random.default_rng(0)
    predicted = rng.random((3, *cube.shape)) < 0.3
    predicted[:, :, :4, :] = True  # a slab every sample agrees on: probability at the clamp
    m.merge(origin, DEFAULT_GEOMETRY, predicted, method="pmm")
    return m


def test_map_layers_are_the_maps_voxels(merged_room):
    m = merged_room
    layers = map_layers(m, max_points=10**7)
    obs = m.voxel_center(m.occupied_voxels("sensor"))
    assert layers.observed.total == len(obs) > 1000
    np.testing.assert_allclose(np.sort(layers.observed.positions, axis=0), np.sort(obs, axis=0))
    pred = layers.predicted
    assert pred.total == len(m.predicted_voxels()) > 0 and pred.shown == pred.total
    assert not m.is_observed(pred.positions).any()  # predicted only where the sensor never was
    assert (pred.values >= 0.5).all() and (pred.values <= 1.0).all()
    np.testing.assert_allclose(pred.values, m.probability(pred.positions, "merged"))
    np.testing.assert_array_equal(pred.colors, predicted_colors(pred.values))
    assert len(np.unique(pred.values)) > 1  # shading has something to show
    assert layers.resolution == 0.1

    small = map_layers(m, max_points=500)
    assert small.observed.shown == 500 and small.observed.total == layers.observed.total
    assert small.predicted.shown == min(500, pred.total)
    # the thinned layer is a subset of the full one
    full = {tuple(p) for p in np.round(layers.observed.positions, 6)}
    assert {tuple(p) for p in np.round(small.observed.positions, 6)} <= full


class _ListSink:
    def __init__(self) -> None:
        self.frames: list[ViewFrame] = []
        self.closed = 0

    def put(self, frame: ViewFrame) -> None:
        self.frames.append(frame)

    def close(self) -> None:
        self.closed += 1

    def linger(self) -> None:
        pass

    def describe(self) -> str:
        return "list"


def test_frames_of_a_sensor_only_run():
    from occdiff.client.robot import RobotConfig, RobotLoop
    from occdiff.client.scans import LidarSettings
    from occdiff.sim.buildings import make_world

    sink = _ListSink()
    view = LiveView(FrameBuilder(map_every=3), sink)
    with RobotLoop(make_world("env2"), None, RobotConfig(lidar=LidarSettings(columns=128), max_poses=7,
                                                         metrics_every=2, snapshots=0)) as loop:
        view.attach(loop)
        loop.run(progress=False)
    view.close()
    view.close()
    assert sink.closed == 1 and view not in loop.observers and view.errors == 0
    kinds = [f.kind for f in sink.frames]
    assert kinds[0] == "static" and kinds[-1] == "final" and "round" not in kinds
    assert kinds.count("pose") == 7
    maps = [f for f in sink.frames if f.kind == "map"]
    assert [f.times["pose"] for f in maps] == [0, 3, 6]
    assert all("round" not in f.times for f in sink.frames)
    last = sink.frames[-1]
    observed = last.entry("world/map/observed")
    assert observed is not None and len(observed.data["positions"]) == loop.primary.occupied_voxels("sensor").shape[0]
    strip = last.entry("world/trajectory")
    assert strip is not None and len(strip.data["strips"][0]) == 7
    ious = [e for f in sink.frames for e in f.entries if e.path == "metrics/iou/explored/bl"]
    assert len(ious) == len([h for h in loop.history if "explored" in h]) >= 3
    assert ious[-1].data["value"] == pytest.approx(loop.history[-1]["explored"]["bl"]["iou"])


def test_a_failing_view_never_stops_the_loop(caplog):
    from occdiff.client.robot import RobotConfig, RobotLoop
    from occdiff.client.scans import LidarSettings
    from occdiff.sim.buildings import make_world

    class Broken(_ListSink):
        def put(self, frame: ViewFrame) -> None:
            if frame.kind != "static":
                raise RuntimeError("viewer gone")

    view = LiveView(FrameBuilder(), Broken())
    with RobotLoop(make_world("env2"), None, RobotConfig(lidar=LidarSettings(columns=128), max_poses=3,
                                                         metrics_every=0, snapshots=0)) as loop:
        view.attach(loop)
        loop.run(progress=False)
    view.close()
    assert len(loop.poses) == 3 and view.errors >= 3
    assert sum("live view failed" in r.getMessage() for r in caplog.records) == 1  # said once, then counted


def test_no_view_is_a_null_view():
    v = open_view(None, command="occdiff robot")
    assert isinstance(v, NullView) and "rerun+save:" in v.describe()


# ------------------------------------------------------------------------------------ without the SDK

def test_a_view_without_the_rerun_sdk_is_one_clear_error(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "rerun", None)  # `import rerun` now raises ImportError
    out = tmp_path / "out"
    rc = cli_main(["robot", "--world", "env2", "--server", "none", "--out", str(out), "--max-poses", "2",
                   "--columns", "64", "--no-pictures", "--no-progress", "--view", f"rerun+save:{tmp_path / 'r.rrd'}"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rerun SDK" in err[0] and 'pip install "occdiff[view]"' in err[0]
    assert not out.exists() and not (tmp_path / "r.rrd").exists()  # refused before the run


# ------------------------------------------------------------------------------------ the real SDK

needs_rerun = pytest.mark.skipif(importlib.util.find_spec("rerun") is None, reason="needs occdiff[view] (rerun-sdk)")


def _read_rrd(path, *, footer: bool = True):
    """Rows per entity from rerun's own reader: ``{entity: [{"pose", "round", "n", "value", ...}]}``
    (``footer=False``: a stream saved by a rerun process stopped with SIGINT, which has no footer and
    makes the reader warn)."""
    import warnings

    from rerun.chunk import RrdReader

    with warnings.catch_warnings():
        if not footer:
            warnings.filterwarnings("ignore", message="RRD file has no footer")
        reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        wanted = ("pose", "round", "Points3D:positions", "Boxes3D:half_sizes", "Boxes3D:centers", "LineStrips3D:strips",
                  "Scalars:scalars", "Boxes3D:labels", "Points3D:colors")
        cols = {n: batch.column(n).to_pylist() for n in batch.schema.names if n in wanted}
        for i in range(batch.num_rows):
            row = {k: cols[k][i] for k in ("pose", "round") if k in cols and cols[k][i] is not None}
            for name, key in (("Points3D:positions", "points"), ("Boxes3D:half_sizes", "half_sizes"),
                              ("Boxes3D:centers", "centers"),
                              ("LineStrips3D:strips", "strips"), ("Scalars:scalars", "value"),
                              ("Boxes3D:labels", "labels"), ("Points3D:colors", "colors")):
                if name in cols and cols[name][i] is not None:
                    row[key] = cols[name][i]
            rows[chunk.entity_path.lstrip("/")].append(row)
    return rows


@pytest.mark.slow
@needs_rerun
def test_a_headless_sensor_only_run_writes_an_rrd(tmp_path, capsys):
    rrd = tmp_path / "view" / "run.rrd"
    out = tmp_path / "out"
    rc = cli_main(["robot", "--world", "env2", "--server", "none", "--out", str(out), "--max-poses", "5",
                   "--columns", "128", "--metrics-every", "2", "--no-pictures", "--no-progress",
                   "--view", f"rerun+save:{rrd}"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert f"open it with `rerun {rrd}`" in printed
    assert f"rerun {rrd}" in (out / "README.md").read_text()  # the report says how to look at it
    rows = _read_rrd(rrd)
    assert [r["pose"] for r in rows["world/robot"]] == [0, 1, 2, 3, 4]
    obs = rows["world/map/observed"]
    assert [r["pose"] for r in obs] == [0, 4]  # the first pose and the end of the run
    assert all(len(r["points"]) > 0 for r in obs) and len(obs[-1]["points"]) > len(obs[0]["points"])
    m = json.loads((out / "metrics.json").read_text())
    assert rows["metrics/map/observed_voxels"][-1]["value"] == [len(obs[-1]["points"])]
    assert len(rows["metrics/iou/explored/bl"]) == sum(1 for h in m["history"] if "explored" in h)
    assert "round" not in {k for r in obs for k in r}  # no round without a server
    assert rows["world"] and "pose" not in rows["world"][0]  # the static axes
    # the viewer's own loader reads it (`rerun PATH.rrd` opens what `rerun rrd verify` accepts)
    from occdiff.client.view.rerun_sink import rerun_binary

    verify = subprocess.run([rerun_binary(), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60)
    assert verify.returncode == 0 and "verified without error" in verify.stdout + verify.stderr


def _rgb(packed: int) -> tuple[int, int, int]:
    """rerun's colours are packed 0xRRGGBBAA."""
    return (packed >> 24) & 255, (packed >> 16) & 255, (packed >> 8) & 255


@pytest.fixture(scope="module")
def tiny_server(tmp_path_factory):
    pytest.importorskip("torch")
    import torch

    from occdiff.model.unet import build_unet, make_card, save_model
    from occdiff.testing import free_port, start_test_server

    torch.manual_seed(0)
    model = tmp_path_factory.mktemp("models") / "tiny"
    save_model(model, build_unet("tiny"), make_card("tiny-view", "tiny"))
    with start_test_server(model, http_port=free_port(), zenoh_endpoint=f"tcp/127.0.0.1:{free_port()}",
                           server_id="view-it", extra_args=["--max-queue-samples", "32"],
                           log_dir=tmp_path_factory.mktemp("serve")) as srv:
        yield srv


@needs_rerun
@pytest.mark.integration
@pytest.mark.slow
def test_the_rrd_of_a_run_against_a_real_server_holds_each_round(tiny_server, tmp_path):
    rrd = tmp_path / "run.rrd"
    out = tmp_path / "out"
    rc = cli_main(["robot", "--world", "env2", "--server", tiny_server.zenoh_endpoint, "--out", str(out),
                   "--max-poses", "8", "--columns", "256", "--steps", "2", "--rc-samples", "2", "--fc-samples", "1",
                   "--frontiers", "1", "--predict-every", "2", "--metrics-every", "4", "--snapshots", "0",
                   "--lockstep", "--no-pictures", "--no-progress", "--view", f"rerun+save:{rrd}"])
    assert rc == 0
    m = json.loads((out / "metrics.json").read_text())
    preds = json.loads((out / "predictions.json").read_text())
    rounds = sorted({p["round"] for p in preds})
    assert m["predictions"]["rounds"] == len(rounds) >= 3 and m["map"]["pmm"]["predicted_voxels"] > 0
    geo = m["geometry"]
    nz, nx, ny = geo["shape"]
    cube_size = [nx * geo["voxel_size"], ny * geo["voxel_size"], nz * geo["voxel_size"]]
    rows = _read_rrd(rrd)

    def per_round(entity):
        got = [r for r in rows[entity] if "round" in r]
        assert sorted(r["round"] for r in got) == rounds, entity  # one frame per round
        return {r["round"]: r for r in got}

    observed, predicted = per_round("world/map/observed"), per_round("world/map/predicted")
    cubes, merged = per_round("world/cubes"), per_round("metrics/round/merged")
    frontiers = per_round("world/frontiers")
    for r in rounds:
        mine = [p for p in preds if p["round"] == r]
        assert len(observed[r]["points"]) > 0
        assert merged[r]["value"] == [sum(1 for p in mine if p["ok"])]
        sent = sorted({(tuple(p["origin"]), p["kind"]) for p in mine})  # a cube's samples may take several requests
        half, centres = np.array(cubes[r]["half_sizes"]), np.array(cubes[r]["centers"])
        got = sorted(zip((tuple(int(v) for v in np.rint((centres - half)[i] / geo["voxel_size"]))
                          for i in range(len(half))), cubes[r]["labels"], strict=True))
        assert got == sent  # each cube of the round, where it was cut, labelled rc / fc
        np.testing.assert_allclose(2 * half, [cube_size] * len(sent), atol=1e-5)
        assert len(frontiers[r].get("points", [])) == sum(1 for k in cubes[r]["labels"] if k == "fc")
    # predictions were merged: red voxels appear, shaded by probability (more than one shade)
    last = predicted[rounds[-1]]
    assert len(last["points"]) > 0
    reds = np.array([_rgb(c) for r in rounds for c in predicted[r].get("colors", [])])
    assert len(reds) and (reds[:, 0] > reds[:, 1]).all() and (reds[:, 0] > reds[:, 2]).all()
    assert len({tuple(c) for c in reds}) > 1
    greens = np.array([_rgb(c) for c in observed[rounds[-1]]["colors"]])
    assert (greens[:, 1] > greens[:, 0]).all() and (greens[:, 1] > greens[:, 2]).all()
    assert rows["metrics/round/latency_s_median"] and all(r["value"][0] > 0 for r in rows["metrics/round/latency_s_median"])
    # the map at the end of the run, after the last round, on the pose timeline only
    assert any(r["pose"] == m["poses"] - 1 and "round" not in r for r in rows["world/map/observed"])


# ------------------------------------------------------------------------------------ serving

def _listening(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.5)
        return s.connect_ex((host, port)) == 0


def _other_address() -> str | None:
    """An address of this machine that is not loopback, if it has one."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))  # no packet is sent: this only picks the outgoing interface
            addr = s.getsockname()[0]
    except OSError:
        return None
    return None if addr.startswith("127.") else addr


@needs_rerun
@pytest.mark.integration
def test_a_served_view_listens_on_loopback_only_and_stops_at_the_end(capsys):
    from occdiff.client.view.rerun_sink import RerunSink
    from occdiff.testing import free_port

    web, grpc = free_port(), free_port()
    sink = RerunSink(parse_view(f"rerun+serve:{web}:{grpc}"), command="occdiff test")
    sink.start()
    try:
        assert sink.proc is not None and sink.proc.poll() is None
        printed = capsys.readouterr().out
        assert f"http://127.0.0.1:{web}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{grpc}%2Fproxy" in printed
        assert "ssh -L" in printed
        with urllib.request.urlopen(f"http://127.0.0.1:{web}/", timeout=10) as resp:
            assert resp.status == 200 and b"<html" in resp.read(4096).lower()
        other = _other_address()
        if other is not None:
            assert not _listening(other, web) and not _listening(other, grpc)
        view = LiveView(FrameBuilder(), sink)
        sink.put(ViewFrame("pose", {"pose": 0}, []))
        view.close()
        assert sink.logged == 2 and sink.errors == 0
        time.sleep(0.2)
        assert sink.proc is None and not _listening("127.0.0.1", web) and not _listening("127.0.0.1", grpc)
    finally:
        sink.linger()


@needs_rerun
def test_a_full_queue_drops_its_oldest_frames():
    from occdiff.client.view.rerun_sink import RerunSink

    sink = RerunSink(ViewSpec("save"), command="occdiff test", queue_depth=2)  # not started: nothing drains it
    for p in range(5):
        sink.put(ViewFrame("pose", {"pose": p}, []))
    assert sink.dropped == 3 and [f.times["pose"] for f in sink._q] == [3, 4]


@needs_rerun
def test_the_viewer_needs_a_display(monkeypatch, tmp_path, capsys):
    from occdiff.client.view import DEFAULT_GRPC_PORT

    if not sys.platform.startswith("linux") or _listening("127.0.0.1", DEFAULT_GRPC_PORT):
        pytest.skip("needs Linux and no viewer already on 127.0.0.1:9876")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert "DISPLAY" not in os.environ
    rc = cli_main(["robot", "--world", "env2", "--server", "none", "--out", str(tmp_path / "out"), "--max-poses", "1",
                   "--columns", "64", "--no-pictures", "--no-progress", "--view", "rerun"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "needs a display" in err and "rerun+save:PATH.rrd" in err


# ------------------------------------------------------------------------------------ occdiff ros

@pytest.mark.slow
@needs_rerun
@pytest.mark.integration
def test_occdiff_ros_records_the_live_map(tmp_path, capsys):
    """``occdiff ros --view rerun+save:`` on real Zenoh: a fake robot writing what rmw_zenoh writes
    replays a short simulated drive; the recording holds every mapped cloud's pose and the map."""
    import threading

    import zenoh
    from bag_writers import write_bag
    from rmw_zenoh_writer import FakeRobot, zconfig
    from rosbags.rosbag2 import Reader

    from occdiff.client.scans import LidarSettings, SimulatedSource
    from occdiff.sim.buildings import make_world
    from occdiff.testing import free_port

    frames = list(SimulatedSource(make_world("env2"), LidarSettings(columns=128), max_frames=3))
    bag = write_bag(tmp_path / "bag", frames, ros1=False, poses="tf")
    with Reader(bag) as r:
        msgs = [(c.topic, bytes(raw)) for c, _t, raw in r.messages()]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rrd = tmp_path / "ros.rrd"
    with zenoh.open(zconfig("router", endpoint)):
        robot = FakeRobot(endpoint, {"/points": "sensor_msgs/msg/PointCloud2", "/tf": "tf2_msgs/msg/TFMessage",
                                     "/tf_static": "tf2_msgs/msg/TFMessage"})
        for topic, raw in msgs:
            if topic == "/tf_static":
                robot.put(topic, raw)

        def replay() -> None:
            end = time.monotonic() + 20
            while not robot.matched() and time.monotonic() < end:
                time.sleep(0.05)
            time.sleep(0.5)  # occdiff's /tf_static history query answered
            for topic, raw in msgs:
                if topic != "/tf_static":
                    robot.put(topic, raw)
                    time.sleep(0.05)

        feeder = threading.Thread(target=replay, daemon=True)
        feeder.start()
        try:
            rc = cli_main(["ros", "--router", endpoint, "--cloud-topic", "/points", "--map-frame", "odom",
                           "--queue-depth", "10", "--duration-s", "8", "--stats-every-s", "2",
                           "--view", f"rerun+save:{rrd}"])
        finally:
            feeder.join(20)
            robot.close()
    assert rc == 0
    out = capsys.readouterr().out
    assert f"open it with `rerun {rrd}`" in out and '"clouds_mapped": 3' in out
    rows = _read_rrd(rrd)
    assert [r["pose"] for r in rows["world/robot"]] == [0, 1, 2]
    assert rows["world/map/observed"] and len(rows["world/map/observed"][-1]["points"]) > 1000


@needs_rerun
@pytest.mark.integration
def test_rerun_mode_streams_to_a_viewer_already_listening(tmp_path, capsys):
    """``--view rerun:PORT`` with a viewer already there streams to it over gRPC; a rerun process
    saving what it receives (``rerun --port PORT --save``) stands in for the viewer's window."""
    import signal

    from occdiff.client.view.rerun_sink import rerun_binary
    from occdiff.testing import free_port

    port, got = free_port(), tmp_path / "received.rrd"
    viewer = subprocess.Popen([rerun_binary(), "--bind", "127.0.0.1", "--port", str(port), "--save", str(got)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 20
        while not _listening("127.0.0.1", port):
            assert viewer.poll() is None and time.monotonic() < end, "the stand-in viewer did not start"
            time.sleep(0.1)
        rc = cli_main(["robot", "--world", "env2", "--server", "none", "--out", str(tmp_path / "out"), "--max-poses",
                       "3", "--columns", "64", "--no-pictures", "--no-progress", "--view", f"rerun:{port}"])
        assert rc == 0
        assert f"streaming to the viewer already listening on 127.0.0.1:{port}" in capsys.readouterr().out
        # what it received is on disk once the file stops growing (bounded: 20 s)
        end, last = time.monotonic() + 20, -1
        while time.monotonic() < end:
            size = got.stat().st_size if got.exists() else 0
            if size and size == last:
                break
            last = size
            time.sleep(0.5)
    finally:
        # SIGINT ends `rerun --save` cleanly; on a loaded machine it can take long, so escalate rather than
        # leave a process behind
        viewer.send_signal(signal.SIGINT)
        try:
            viewer.wait(20)
        except subprocess.TimeoutExpired:
            viewer.kill()
            viewer.wait(10)
    rows = _read_rrd(got, footer=False)
    assert [r["pose"] for r in rows["world/robot"]] == [0, 1, 2]
    assert rows["world/map/observed"] and len(rows["world/map/observed"][-1]["points"]) > 0


@needs_rerun
@pytest.mark.integration
def test_a_viewer_that_cannot_open_its_window_is_one_clear_error(monkeypatch, tmp_path, capsys):
    from occdiff.testing import free_port

    if not sys.platform.startswith("linux"):
        pytest.skip("an X display name is a Linux notion here")
    monkeypatch.setenv("DISPLAY", ":987")  # no X server there
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    rc = cli_main(["robot", "--world", "env2", "--server", "none", "--out", str(tmp_path / "out"), "--max-poses", "1",
                   "--columns", "64", "--no-pictures", "--no-progress", "--view", f"rerun:{free_port()}"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the rerun viewer did not start" in err[0] and "X server" in err[0]
    assert "\x1b[" not in err[0]  # the binary's colours are taken out
