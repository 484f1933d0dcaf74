"""Recorded data as robot-loop input: folders of point clouds with poses, ROS 1 and ROS 2 bags
(written here with rosbags' writers), and the loop fed from them."""

from __future__ import annotations

import json
import math
import shutil
import struct

import numpy as np
import pytest
from bag_writers import cloud_msg, write_bag, write_folder

from occdiff.client.recordings import (
    BagRecording,
    FolderRecording,
    Transform,
    open_recording,
    pointcloud2_xyz,
)
from occdiff.client.robot import RobotConfig, RobotLoop
from occdiff.client.scans import LidarSettings, SimulatedSource
from occdiff.shared.errors import DataError

N_FRAMES = 4


@pytest.fixture(scope="module")
def world():
    from occdiff.sim.buildings import make_world

    return make_world("env2")


@pytest.fixture(scope="module")
def frames(world):
    return list(SimulatedSource(world, LidarSettings(columns=256), max_frames=N_FRAMES))


def _same_frames(got, want, *, atol=2e-4):
    assert len(got) == len(want)
    for g, w in zip(got, want, strict=True):
        np.testing.assert_allclose(g.origin, w.origin, atol=1e-9)
        assert g.yaw == pytest.approx(w.yaw, abs=1e-9)
        assert g.points.shape == w.points.shape and g.points.dtype == np.float32
        np.testing.assert_allclose(g.points, w.points, atol=atol)


@pytest.mark.parametrize(("fmt", "poses", "points_frame"),
                         [("npy", "csv", "sensor"), ("pcd", "json", "sensor"), ("ply", "json", "map")])
def test_folder_roundtrip(tmp_path, frames, fmt, poses, points_frame):
    folder = write_folder(tmp_path / "rec", frames, fmt=fmt, poses=poses, points_frame=points_frame)
    rec = open_recording(folder)
    assert isinstance(rec, FolderRecording) and len(rec) == N_FRAMES and rec.points_frame == points_frame
    got = list(rec)
    _same_frames(got, frames)
    assert [g.stamp for g in got] == [f.stamp for f in frames]


def test_folder_without_file_column_pairs_sorted_files(tmp_path, frames):
    folder = write_folder(tmp_path / "rec", frames)
    lines = (folder / "poses.csv").read_text().splitlines()
    (folder / "poses.csv").write_text("\n".join([lines[0].replace("file,", "")]
                                                + [ln.split(",", 1)[1] for ln in lines[1:]]) + "\n")
    _same_frames(list(FolderRecording(folder)), frames)


def test_folder_yaw_column_and_identity_default(tmp_path):
    folder = tmp_path / "rec"
    folder.mkdir()
    np.save(folder / "a.npy", np.array([[1.0, 0.0, 0.0]]))
    np.save(folder / "b.npy", np.array([[1.0, 0.0, 0.0]]))
    (folder / "poses.csv").write_text("file,x,y,z,yaw\na.npy,1,2,3,1.5707963267948966\nb.npy,0,0,1,\n")
    a, b = list(FolderRecording(folder))
    np.testing.assert_allclose(a.points, [[1.0, 3.0, 3.0]], atol=1e-6)  # +x of the sensor is +y of the map
    np.testing.assert_allclose(b.points, [[1.0, 0.0, 1.0]], atol=1e-6)
    assert a.stamp == 0.0 and b.stamp == 1.0 and b.yaw == 0.0


@pytest.mark.parametrize(("setup", "match"), [
    (lambda d: None, "no poses.csv or poses.json"),
    (lambda d: (d / "poses.csv").write_text("file,x,y\na.npy,1,2\n"), r"missing column\(s\) \['z'\]"),
    (lambda d: (d / "poses.csv").write_text("x,y,z\n1,2,3\n4,5,6\n"), "2 poses but 1 point files"),
    (lambda d: (d / "poses.csv").write_text("file,x,y,z\nnope.npy,1,2,3\n"), "does not exist"),
    (lambda d: (d / "poses.csv").write_text("file,x,y,z\na.npy,1,zz,3\n"), "position must be a number"),
    (lambda d: (d / "poses.json").write_text("{not json"), "not valid JSON"),
    (lambda d: (d / "poses.json").write_text(json.dumps({"poses": [{"file": "a.npy"}]})), "no position"),
    (lambda d: (d / "poses.json").write_text(json.dumps({"frame": "world", "poses": [
        {"file": "a.npy", "position": [0, 0, 0]}]})), "points frame must be"),
    (lambda d: (d / "poses.json").write_text(json.dumps([{"file": "a.npy", "position": [0, 0, 0],
                                                          "orientation": [0, 0, 0, 0]}])), "bad transform"),
])
def test_folder_errors(tmp_path, setup, match):
    d = tmp_path / "rec"
    d.mkdir()
    np.save(d / "a.npy", np.zeros((3, 3)))
    setup(d)
    with pytest.raises(DataError, match=match):
        FolderRecording(d)


def test_bad_point_file_is_a_data_error(tmp_path):
    d = tmp_path / "rec"
    d.mkdir()
    np.save(d / "a.npy", np.zeros((3, 2)))
    (d / "poses.csv").write_text("file,x,y,z\na.npy,0,0,0\n")
    with pytest.raises(DataError, match=r"\(N, 3\) numeric"):
        list(FolderRecording(d))
    (d / "b.pcd").write_bytes(b"# .PCD\nVERSION .7\n")
    (d / "poses.csv").write_text("file,x,y,z\nb.pcd,0,0,0\n")
    with pytest.raises(DataError):
        list(FolderRecording(d))


def test_open_recording_errors(tmp_path):
    with pytest.raises(DataError, match="no recording at"):
        open_recording(tmp_path / "missing")
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(DataError, match="neither a folder"):
        open_recording(tmp_path / "x.txt")
    (tmp_path / "broken.bag").write_bytes(b"not a bag at all")
    with pytest.raises(DataError, match="not a readable ROS 1 / ROS 2 bag"):
        open_recording(tmp_path / "broken.bag")


@pytest.mark.parametrize(("ros1", "poses", "padded"), [(False, "odom", False), (True, "tf", True),
                                                        (False, "tf", True), (True, "odom", False)])
def test_bag_roundtrip(tmp_path, frames, ros1, poses, padded):
    path = write_bag(tmp_path / ("run.bag" if ros1 else "run"), frames, ros1=ros1, poses=poses, padded=padded)
    rec = open_recording(path)
    assert isinstance(rec, BagRecording) and len(rec) == N_FRAMES
    assert rec.map_frame == ("odom" if poses == "odom" else None)
    got = list(rec)
    assert rec.skipped == 0
    _same_frames(got, frames)
    assert got[1].stamp == pytest.approx(100.0 + frames[1].stamp, abs=1e-6)


def test_bag_interpolates_between_poses(tmp_path, frames):
    """Clouds stamped between two odometry messages get the interpolated pose."""
    path = write_bag(tmp_path / "run", frames[:2], ros1=False)
    rec = BagRecording(path)
    mid = rec._tf.lookup("odom", "lidar", 100.0 + (frames[0].stamp + frames[1].stamp) / 2)
    assert mid is not None
    np.testing.assert_allclose(mid.t, (frames[0].origin + frames[1].origin) / 2, atol=1e-9)
    assert rec._tf.lookup("odom", "lidar", 100.0 + frames[1].stamp + 5.0) is None  # past the poses: unknown
    assert rec._tf.lookup("odom", "nowhere", 100.0) is None


def test_bag_skips_clouds_without_pose_and_checks_topics(tmp_path, frames):
    path = write_bag(tmp_path / "run", frames[:2], ros1=False)
    with pytest.raises(DataError, match="no PointCloud2 topic '/lidar'"):
        BagRecording(path, cloud_topic="/lidar")
    with pytest.raises(DataError, match="no Odometry topic"):
        BagRecording(path, odom_topic="/nope")
    rec = BagRecording(path, map_frame="elsewhere")
    assert list(rec) == [] and rec.skipped == 2


def test_pointcloud2_parser_layouts():
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.LATEST)
    pts = np.array([[1.0, 2.0, 3.0], [np.nan, 0.0, 0.0], [-4.5, 5.25, 0.125]])
    msg = cloud_msg(ts, 1.0, "l", pts, ros1=False, padded=True)
    np.testing.assert_array_equal(pointcloud2_xyz(msg), pts[[0, 2]].astype(np.float32))
    # big-endian float64 fields in a 2 x 2 cloud with padded rows
    field = ts.types["sensor_msgs/msg/PointField"]
    fields = [field(name=n, offset=8 * i, datatype=8, count=1) for i, n in enumerate("xyz")]
    grid = np.arange(12, dtype=np.float64).reshape(4, 3)
    rows = np.zeros((2, 2 * 24 + 8), dtype=np.uint8)
    rows[:, :48] = grid.astype(">f8").view(np.uint8).reshape(2, 48)
    big = ts.types["sensor_msgs/msg/PointCloud2"](header=msg.header, height=2, width=2, fields=fields,
                                                   is_bigendian=True, point_step=24, row_step=56,
                                                   data=rows.reshape(-1), is_dense=True)
    np.testing.assert_array_equal(pointcloud2_xyz(big), grid.astype(np.float32))
    no_z = ts.types["sensor_msgs/msg/PointCloud2"](header=msg.header, height=1, width=1, fields=fields[:2],
                                                    is_bigendian=False, point_step=24, row_step=24,
                                                    data=np.zeros(24, np.uint8), is_dense=True)
    with pytest.raises(DataError, match="no field 'z'"):
        pointcloud2_xyz(no_z)
    short = ts.types["sensor_msgs/msg/PointCloud2"](header=msg.header, height=1, width=4, fields=fields,
                                                     is_bigendian=False, point_step=24, row_step=96,
                                                     data=np.zeros(24, np.uint8), is_dense=True)
    with pytest.raises(DataError, match="too few"):
        pointcloud2_xyz(short)


def test_transform_algebra():
    rng = np.random.default_rng(0)
    a = Transform.make(rng.normal(size=3), rng.normal(size=4))
    b = Transform.make(rng.normal(size=3), rng.normal(size=4))
    p = rng.normal(size=(5, 3))
    np.testing.assert_allclose((a @ b).apply(p), a.apply(b.apply(p)), atol=1e-12)
    np.testing.assert_allclose(a.inverse().apply(a.apply(p)), p, atol=1e-12)


def test_slerp_takes_the_shorter_way_at_constant_rate():
    from occdiff.client.recordings import _slerp

    def yaw_q(deg):
        return np.array([0.0, 0.0, math.sin(math.radians(deg) / 2), math.cos(math.radians(deg) / 2)])

    for s, want in ((0.0, 10.0), (0.25, 30.0), (0.5, 50.0), (1.0, 90.0)):
        got = Transform(np.zeros(3), _slerp(yaw_q(10.0), yaw_q(90.0), s)).yaw
        assert math.degrees(got) == pytest.approx(want, abs=1e-9)
    # -q is the same rotation: still the 80 degrees between them, not the long way round
    mid = Transform(np.zeros(3), _slerp(yaw_q(10.0), -yaw_q(90.0), 0.5)).yaw
    assert math.degrees(mid) == pytest.approx(50.0, abs=1e-9)


@pytest.mark.parametrize("kind", ["folder", "ros2"])
def test_loop_on_a_recording_matches_the_simulated_run(tmp_path, world, frames, kind):
    """The same scans from a recording build the same sensor map as the simulator's, scored on the same truth."""
    cfg = RobotConfig(metrics_every=2, snapshots=0)
    direct = RobotLoop(SimulatedSource(world, LidarSettings(columns=256), max_frames=N_FRAMES), None, cfg, truth=world)
    direct.run(progress=False)
    path = (write_folder(tmp_path / "rec", frames, poses="json", points_frame="map") if kind == "folder"
            else write_bag(tmp_path / "bag", frames, ros1=False))
    replay = RobotLoop(open_recording(path), None, cfg, truth=world)
    summary = replay.run(progress=False)
    assert summary["poses"] == N_FRAMES and replay.primary.scans == N_FRAMES
    a = {tuple(v) for v in direct.primary.occupied_voxels()}
    b = {tuple(v) for v in replay.primary.occupied_voxels()}
    if kind == "folder":
        assert a == b  # map-frame points stored exactly: voxel for voxel
    else:
        assert len(a ^ b) <= 0.001 * len(a)  # sensor-frame float32 round trips move the odd point by a hair
    assert summary["final"]["explored"]["bl"]["iou"] == pytest.approx(
        direct.summary()["final"]["explored"]["bl"]["iou"], abs=0.002)


# ------------------------------------------------------------------------------------ MCAP

MCAP_MAGIC = b"\x89MCAP0\r\n"


@pytest.fixture(scope="module")
def bags(tmp_path_factory, frames):
    """The same drive as a sqlite3 bag, an MCAP bag folder and a bare ``.mcap`` file."""
    d = tmp_path_factory.mktemp("bags")
    sqlite = write_bag(d / "sqlite", frames, ros1=False, poses="tf")
    mcap = write_bag(d / "mcap", frames, ros1=False, poses="tf", storage="mcap")
    bare = d / "drive.mcap"
    shutil.copy(next(mcap.glob("*.mcap")), bare)
    assert "storage_identifier: mcap" in (mcap / "metadata.yaml").read_text()
    assert "storage_identifier: sqlite3" in (sqlite / "metadata.yaml").read_text()
    assert bare.read_bytes()[:8] == MCAP_MAGIC and not (d / "metadata.yaml").exists()
    return {"sqlite3": sqlite, "mcap": mcap, "mcap file of the folder": next(mcap.glob("*.mcap")), "bare": bare}


@pytest.mark.parametrize("kind", ["mcap", "mcap file of the folder", "bare"])
def test_mcap_bags_give_the_frames_of_the_sqlite3_bag(bags, frames, kind):
    rec = open_recording(bags[kind])
    assert isinstance(rec, BagRecording) and len(rec) == N_FRAMES and rec.cloud_topic == "/points"
    got = list(rec)
    assert rec.skipped == 0
    ref = list(open_recording(bags["sqlite3"]))
    for g, r in zip(got, ref, strict=True):  # the same bytes in another container: the very same frames
        assert g.stamp == r.stamp and g.yaw == r.yaw
        np.testing.assert_array_equal(g.points, r.points)
        np.testing.assert_array_equal(g.origin, r.origin)
    _same_frames(got, frames)


@pytest.mark.slow
def test_occdiff_robot_on_mcap_builds_the_sqlite3_map(bags, tmp_path, capsys):
    from occdiff.cli import main as cli_main
    from occdiff.client.mapping.map import OccupancyMap

    maps = {}
    for kind in ("sqlite3", "mcap", "bare"):
        out = tmp_path / kind.replace(" ", "-")
        assert cli_main(["robot", "--recording", str(bags[kind]), "--server", "none", "--out", str(out),
                         "--no-pictures", "--no-progress", "--metrics-every", "0", "--save-map"]) == 0
        assert f"occdiff robot: {N_FRAMES} poses" in capsys.readouterr().out
        assert json.loads((out / "metrics.json").read_text())["poses"] == N_FRAMES
        m = OccupancyMap.load(out / "map.npz")
        maps[kind] = ({tuple(v) for v in m.occupied_voxels()}, {tuple(v) for v in m.free_voxels()}, m.scans)
    occ, free, scans = maps["sqlite3"]
    assert len(occ) > 1000 and len(free) > 5 * len(occ) and scans == N_FRAMES
    assert maps["mcap"] == maps["sqlite3"] and maps["bare"] == maps["sqlite3"]


def _mcap_chunk_records(data: bytes) -> list[tuple[int, int]]:
    """``(opcode, offset)`` of the records inside an uncompressed MCAP file's first chunk."""
    off = 8
    while data[off] != 0x06:  # top-level records up to the first Chunk
        off += 9 + struct.unpack_from("<Q", data, off + 1)[0]
    end = off + 9 + struct.unpack_from("<Q", data, off + 1)[0]
    compression_len = struct.unpack_from("<I", data, off + 9 + 28)[0]
    assert compression_len == 0, "the test bag's chunks are not compressed"
    inner = off + 9 + 28 + 4 + 8
    out = []
    while inner < end:
        out.append((data[inner], inner))
        inner += 9 + struct.unpack_from("<Q", data, inner + 1)[0]
    return out


def _bad_record_length(data: bytes) -> bytes:
    """The last message record of the chunk (a cloud) claims more bytes than the file holds."""
    _op, at = [r for r in _mcap_chunk_records(data) if r[0] == 0x05][-1]
    bad = bytearray(data)
    struct.pack_into("<Q", bad, at + 1, 2**62)
    return bytes(bad)


@pytest.mark.parametrize(("case", "says"), [
    ("empty", "not a readable ROS 2 MCAP bag (truncated or corrupt?): AnyReaderError: File '"),
    ("not mcap", "not a readable ROS 2 MCAP bag (truncated or corrupt?): AnyReaderError: File magic is invalid"),
    ("cut in half", "not a readable ROS 2 MCAP bag (truncated or corrupt?): AnyReaderError: File end magic is invalid"),
    ("last 10 bytes lost", "File end magic is invalid"),
    ("cut in half, in its folder", "not a readable ROS 2 MCAP bag (truncated or corrupt?)"),
    ("bad record length", "reading /tf, /tf_static failed after 0 message(s): ReaderError: Truncated record"),
    ("no clouds", "the PointCloud2 topic '/points' holds no messages"),
    ("other topic", "no PointCloud2 topic '/lidar' (PointCloud2 topics: ['/points'])"),
])
def test_bad_mcap_is_one_error_line_and_exit_2(bags, frames, tmp_path, capsys, case, says):
    from occdiff.cli import main as cli_main

    data = bags["bare"].read_bytes()
    path, extra = tmp_path / "bad.mcap", []
    if case == "empty":
        path.write_bytes(b"")
    elif case == "not mcap":
        path.write_bytes(b"#ROSBAG V2.0\n" + bytes(100))
    elif case == "cut in half":
        path.write_bytes(data[:len(data) // 2])
    elif case == "last 10 bytes lost":
        path.write_bytes(data[:-10])
    elif case == "cut in half, in its folder":
        path = tmp_path / "bag"
        shutil.copytree(bags["mcap"], path)
        f = next(path.glob("*.mcap"))
        f.write_bytes(data[:len(data) // 2])
    elif case == "bad record length":
        path.write_bytes(_bad_record_length(data))
    elif case == "no clouds":
        path = write_bag(tmp_path / "noclouds", [], ros1=False, poses="tf", storage="mcap")
    else:
        shutil.copy(bags["bare"], path)
        extra = ["--cloud-topic", "/lidar"]
    rc = cli_main(["robot", "--recording", str(path), "--server", "none", "--out", str(tmp_path / "out"),
                   "--no-pictures", "--no-progress", *extra])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "Traceback" not in err and err.count("\n") == 1, err
    assert err.startswith("occdiff robot: error: ") and says in err, err
    assert f"error: {path}: " in err, err  # names the bag
