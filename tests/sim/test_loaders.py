"""Map loaders on small files the tests write themselves (headers by hand, not via our writers)."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from occdiff.shared.errors import DataError
from occdiff.sim.loaders import load_world, read_pcd, read_ply, write_pcd, write_ply

VS = 0.1


def _box_room() -> np.ndarray:
    """Voxel centres of a 3 m x 2 m room: floor at k=-1 and walls up to 2 m; (N, 3) metres."""
    ijk = []
    for i in range(-15, 15):
        for j in range(-10, 10):
            ijk.append((i, j, -1))
            if i in (-15, 14) or j in (-10, 9):
                ijk += [(i, j, k) for k in range(0, 20)]
    return (np.asarray(ijk, dtype=np.float64) + 0.5) * VS


def _voxels(points: np.ndarray) -> set[tuple[int, int, int]]:
    return {tuple(v) for v in np.floor(points / VS).astype(int).tolist()}


def _pcd_header(n: int, data: str, fields: str = "x y z", size: str = "4 4 4", type_: str = "F F F",
                count: str = "1 1 1") -> bytes:
    return (f"# .PCD v0.7\nVERSION 0.7\nFIELDS {fields}\nSIZE {size}\nTYPE {type_}\nCOUNT {count}\n"
            f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n").encode()


def _lzf_literals(data: bytes) -> bytes:
    """A valid LZF stream made of literal runs only (no compression, but a real stream to decode)."""
    out = bytearray()
    for i in range(0, len(data), 32):
        chunk = data[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def test_pcd_ascii_binary_and_compressed_agree(tmp_path):
    pts = _box_room()
    n = len(pts)
    # ascii, with an extra intensity field and a NaN point that must be dropped
    rows = "".join(f"{x:.4f} {y:.4f} {z:.4f} 7\n" for x, y, z in pts) + "nan nan nan 0\n"
    (tmp_path / "a.pcd").write_bytes(_pcd_header(n + 1, "ascii", "x y z intensity", "4 4 4 4", "F F F F",
                                                 "1 1 1 1") + rows.encode())
    # binary: x y z float32 plus a uint8 ring field in the record
    rec = b"".join(struct.pack("<fffB", *p, 3) for p in pts)
    (tmp_path / "b.pcd").write_bytes(_pcd_header(n, "binary", "x y z ring", "4 4 4 1", "F F F U", "1 1 1 1") + rec)
    # binary_compressed: column-major fields, LZF
    cols = pts.astype("<f4").T.copy().tobytes()
    comp = _lzf_literals(cols)
    (tmp_path / "c.pcd").write_bytes(_pcd_header(n, "binary_compressed") + struct.pack("<II", len(comp), len(cols))
                                     + comp)
    want = _voxels(pts)
    for name in ("a.pcd", "b.pcd", "c.pcd"):
        got = read_pcd(tmp_path / name)
        assert got.shape == (n, 3), name
        assert _voxels(got) == want, name
        w = load_world(tmp_path / name)
        assert {tuple(v) for v in w.occupied_voxels().tolist()} == want, name


def test_ply_ascii_and_binary(tmp_path):
    pts = _box_room()
    n = len(pts)
    head = "ply\nformat {fmt} 1.0\ncomment test\nelement vertex {n}\nproperty float x\nproperty float y\n" \
           "property float z\nproperty uchar red\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n"
    body = "".join(f"{x:.4f} {y:.4f} {z:.4f} 255\n" for x, y, z in pts)
    (tmp_path / "a.ply").write_bytes(head.format(fmt="ascii", n=n).encode() + body.encode())
    rec_le = b"".join(struct.pack("<fffB", *p, 1) for p in pts)
    rec_be = b"".join(struct.pack(">fffB", *p, 1) for p in pts)
    (tmp_path / "le.ply").write_bytes(head.format(fmt="binary_little_endian", n=n).encode() + rec_le)
    (tmp_path / "be.ply").write_bytes(head.format(fmt="binary_big_endian", n=n).encode() + rec_be)
    for name in ("a.ply", "le.ply", "be.ply"):
        got = read_ply(tmp_path / name)
        assert _voxels(got) == _voxels(pts), name


def test_writers_roundtrip_and_resample(tmp_path):
    # 2 cm points resample onto the 0.1 m lattice: a dense patch becomes one voxel layer
    g = np.stack(np.meshgrid(np.arange(0.0, 1.0, 0.02), np.arange(0.0, 1.0, 0.02), [0.01], indexing="ij"),
                 axis=-1).reshape(-1, 3)
    for binary in (True, False):
        write_pcd(tmp_path / "p.pcd", g, binary=binary)
        write_ply(tmp_path / "p.ply", g, binary=binary)
        for f in ("p.pcd", "p.ply"):
            w = load_world(tmp_path / f, plan=False)
            v = w.occupied_voxels()
            assert len(v) == 100 and set(v[:, 2].tolist()) == {0}


def test_octomap_bt_and_ot(tmp_path):
    import pyoctomap
    pts = _box_room()
    for res in (0.1, 0.05):
        tree = pyoctomap.OcTree(res)
        for p in pts:
            tree.updateNode(p.astype(np.float64), True)
        tree.updateNode(np.array([0.05, 0.05, 1.05]), False)  # a free leaf must not load as occupied
        tree.writeBinary(str(tmp_path / f"m{res}.bt"))
        tree.write(str(tmp_path / f"m{res}.ot"))
        for suffix in ("bt", "ot"):
            w = load_world(tmp_path / f"m{res}.{suffix}")
            got = {tuple(v) for v in w.occupied_voxels().tolist()}
            assert got == _voxels(pts), (res, suffix)
            # the derived plan: floor at k=-1, inside the walls navigable
            assert w.floor_z == pytest.approx(0.0)
            assert w.plan_free(np.array([[0.0, 0.0]]))[0]
            assert not w.plan_free(np.array([[1.45, 0.0]]))[0]


def test_octomap_coarse_leaf_fills_its_voxels(tmp_path):
    import pyoctomap
    tree = pyoctomap.OcTree(0.2)
    tree.updateNode(np.array([0.1, 0.1, 0.1]), True)
    tree.writeBinary(str(tmp_path / "c.bt"))
    w = load_world(tmp_path / "c.bt", plan=False)
    assert {tuple(v) for v in w.occupied_voxels().tolist()} == {(i, j, k) for i in (0, 1) for j in (0, 1)
                                                                for k in (0, 1)}


@pytest.mark.parametrize("content,suffix,match", [
    (b"hello", ".pcd", "not a readable PCD file .*fields: Field required"),
    (_pcd_header(10, "binary") + b"\0" * 5, ".pcd", "truncated"),
    (_pcd_header(1, "ascii", "a b c") + b"1 2 3\n", ".pcd", "no 'x'"),
    (_pcd_header(1, "weird") + b"1 2 3\n", ".pcd", "data: Input should be 'ascii'"),
    (b"not a ply", ".ply", "not a readable PLY file .*expected .ply."),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n" + b"\0" * 7, ".ply", "early end-of-file"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n", ".ply", "no 'y'"),
    (b"xyz", ".xyz", "unknown map format"),
    (b"garbage", ".bt", "OctoMap|could not read"),
])
def test_bad_files_raise_data_error(tmp_path, content, suffix, match):
    f = tmp_path / f"bad{suffix}"
    f.write_bytes(content)
    with pytest.raises(DataError, match=match):
        load_world(f)


def test_missing_file(tmp_path):
    with pytest.raises(DataError, match="no such"):
        load_world(tmp_path / "nope.pcd")


def test_leaf_boxes_by_centre_and_by_any_overlap():
    from occdiff.sim.loaders import leaf_boxes

    lo = np.array([[0.08, 0.08, 0.08], [0.0, 0.0, 0.0], [0.56, 0.0, 0.0]])
    size = np.array([0.08, 0.2, 0.08])
    centre = leaf_boxes(lo, size, 0.1, "centre")
    anyov = leaf_boxes(lo, size, 0.1, "any")
    assert centre[0].tolist() == [[1, 1, 1], [2, 2, 2]]  # the voxel holding the small leaf's centre
    assert anyov[0].tolist() == [[0, 0, 0], [2, 2, 2]]  # both voxels it overlaps, per axis
    assert centre[1].tolist() == anyov[1].tolist() == [[0, 0, 0], [2, 2, 2]]  # on the grid: the same
    assert centre[2, :, 0].tolist() == [6, 7]  # [0.56, 0.64) holds no voxel centre: its own centre's voxel


def test_octomap_on_another_grid_says_how_it_was_resampled(tmp_path):
    import pyoctomap

    tree = pyoctomap.OcTree(0.08)
    tree.updateNode(np.array([0.12, 0.12, 0.12]), True)  # the cell [0.08, 0.16)^3
    for x in np.arange(0.04, 1.6, 0.08):
        tree.updateNode(np.array([x, 0.44, 0.04]), False)
    tree.writeBinary(str(tmp_path / "fine.bt"))
    by_centre = load_world(tmp_path / "fine.bt", plan=False)
    by_any = load_world(tmp_path / "fine.bt", plan=False, resample="any")
    assert by_centre.n_occupied == 1 and by_any.n_occupied == 8
    r = by_centre.meta["resampling"]
    assert r["resampled"] and r["file_resolution_m"] == pytest.approx(0.08) and r["rule"] == "centre"
    assert ("OctoMap resampled from its 0.08 m cells onto the 0.1 m grid by 'centre'" in r["message"]
            and "1 occupied leaves -> 1 occupied voxels" in r["message"])
    # free leaves are the only free truth; the rest of the box is unknown
    assert by_centre.free is not None and by_centre.free.n_occupied == 16
    cube = by_centre.cube((0, 0, 0))
    from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN
    assert cube[1, 1, 1] == OCCUPIED and cube[0, 5, 4] == FREE and cube[5, 5, 5] == UNKNOWN
    known = by_centre.known_block((0, 4, 0), (16, 1, 1))
    assert known[:, 0, 0].all()


def test_octomap_without_free_leaves_reads_like_a_point_cloud(tmp_path):
    import pyoctomap

    tree = pyoctomap.OcTree(0.1)
    tree.updateNode(np.array([0.05, 0.05, 0.05]), True)
    tree.writeBinary(str(tmp_path / "occ.bt"))
    w = load_world(tmp_path / "occ.bt", plan=False)
    assert w.free is None and w.cube((0, 0, 0))[0, 1, 1] != 0
    assert "no free leaves" in w.meta["resampling"]["message"]


def test_a_two_voxel_floor_loads_with_its_top_as_the_floor_and_the_same_truth(tmp_path):
    """A map whose floor slab is two voxels thick: the robot stands on the top one (floor_z 0, not -0.1 m),
    and the truth under the surface is unknown, as in the procedural world the map was written from."""
    from occdiff.shared.cube import DEFAULT_GEOMETRY
    from occdiff.sim.buildings import Plan

    plan = Plan(60, 40, wall=2, slab=2)
    plan.add("room", (10, 50, 10, 30), 2.6)
    w = plan.to_world("slab2", {"waypoints": []})
    write_ply(tmp_path / "slab2.ply", (w.occupied_voxels() + 0.5) * 0.1)
    loaded = load_world(tmp_path / "slab2.ply")
    assert loaded.floor_z == pytest.approx(0.0) and loaded.hide_under_floor
    origin = DEFAULT_GEOMETRY.origin_for_center((3.0, 2.0, 1.0))
    w.hide_unobservable = False  # the file holds every voxel, the far faces of the walls too: the floor's rule alone
    assert np.array_equal(loaded.cube(origin), w.cube(origin))
