"""Dataset shards: generation, manifest, roundtrip, split by world, augmentation."""

from __future__ import annotations

import json

import numpy as np
import pytest

from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN
from occdiff.shared.errors import DataError
from occdiff.sim.dataset import (
    DatasetParams,
    augment,
    generate,
    load_split,
    split_world_ids,
    world_cubes,
    write_shard,
)
from occdiff.sim.shards import iter_shards, read_manifest

SMALL = DatasetParams(cubes_per_world=5, max_poses=6, lidar_columns=256, fc_candidates=8)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "d"
    m = generate(out, 3, seed=4, params=SMALL, shard_size=4, progress=False)
    return out, m


def test_manifest_and_splits(tiny):
    out, m = tiny
    assert read_manifest(out) == json.loads((out / "manifest.json").read_text()) == m
    s = m["splits"]
    assert s["train"]["world_ids"] == [0] and s["val"]["world_ids"] == [1] and s["test"]["world_ids"] == [2]
    assert s["test"]["world_seeds"] == [4_000_002]
    assert all(s[k]["n"] == 5 for k in s)
    assert s["train"]["counts"] == {"rc": 2, "fc": 2, "random": 1}
    assert m["geometry"] == {"shape": [23, 64, 64], "voxel_size": 0.1, "z_below": 1.3}
    assert s["train"]["shards"] == ["train/shard-00000.npz", "train/shard-00001.npz"]  # 4 + 1 cubes


def test_roundtrip_and_content(tiny):
    out, _ = tiny
    d = load_split(out, "train")
    assert d["truth"].shape == (5, 23, 64, 64) and d["truth"].dtype == np.uint8
    assert d["observed"].shape == d["truth"].shape and d["observed"].dtype == np.uint8
    assert d["origin"].dtype == np.int64 and d["world"].dtype == np.int32 and d["kind"].dtype == np.uint8
    assert set(np.unique(d["truth"])) <= {UNKNOWN, FREE, OCCUPIED}
    assert 0 < np.mean(d["truth"] == UNKNOWN) < 0.05  # only the layer under the floor's surface
    assert list(d["kind"]) == [0, 1, 0, 1, 2] or sorted(d["kind"]) == [0, 0, 1, 1, 2]
    rc = d["observed"][d["kind"] == 0]
    assert 0.05 < np.mean(rc == UNKNOWN) < 0.95  # world 0 of seed 4 starts in an open hall
    # what the robot saw as occupied is occupied in truth, nearly always
    obs = d["observed"]
    assert np.mean(d["truth"][obs == OCCUPIED] == OCCUPIED) > 0.85
    # kinds and limit
    fc = load_split(out, "train", kinds=("fc",))
    assert len(fc["kind"]) == 2 and set(fc["kind"]) == {1}
    assert len(load_split(out, "train", kinds=[0, "random"], limit=2)["kind"]) == 2
    assert len(list(iter_shards(out, "val"))) == 2
    # test worlds never appear in training
    assert set(load_split(out, "test")["world"]) == {2} and set(load_split(out, "train")["world"]) == {0}


def test_deterministic(tiny, tmp_path):
    out, _ = tiny
    a = world_cubes(2, 4, SMALL)
    b = load_split(out, "test")
    for k in ("truth", "observed", "origin", "kind", "center"):
        assert np.array_equal(a[k], b[k]), k


def test_shard_roundtrip_exact(tmp_path):
    rng = np.random.default_rng(0)
    arrays = {"truth": rng.integers(1, 3, (3, 23, 64, 64), dtype=np.uint8),
              "observed": rng.integers(0, 3, (3, 23, 64, 64), dtype=np.uint8),
              "origin": rng.integers(-100, 100, (3, 3)).astype(np.int64),
              "world": np.array([5, 5, 6], np.int32), "kind": np.array([0, 1, 2], np.uint8),
              "center": rng.random((3, 3)).astype(np.float32)}
    (tmp_path / "train").mkdir()
    write_shard(tmp_path / "train" / "shard-00000.npz", arrays)
    got = load_split(tmp_path, "train")
    for k, v in arrays.items():
        assert got[k].dtype == v.dtype and np.array_equal(got[k], v)
    with pytest.raises(DataError, match="missing"):
        write_shard(tmp_path / "x.npz", {"truth": arrays["truth"]})


def test_errors(tmp_path, tiny):
    out, _ = tiny
    with pytest.raises(DataError, match="manifest"):
        read_manifest(tmp_path)
    with pytest.raises(DataError, match="split"):
        load_split(out, "training")
    with pytest.raises(DataError, match="kind"):
        load_split(out, "train", kinds=("xyz",))
    with pytest.raises(DataError, match="already"):
        generate(out, 3, params=SMALL, progress=False)
    with pytest.raises(DataError, match="leave none for training"):
        split_world_ids(2, 0.5, 0.4)
    (tmp_path / "train").mkdir()
    (tmp_path / "train" / "shard-00000.npz").write_bytes(b"not a zip")
    with pytest.raises(DataError, match="unreadable"):
        load_split(tmp_path, "train")
    with pytest.raises(DataError):
        DatasetParams(rc_fraction=0.8, fc_fraction=0.5)


def test_split_world_ids():
    s = split_world_ids(50)
    assert (len(s["train"]), len(s["val"]), len(s["test"])) == (40, 5, 5)
    # evaluation-only datasets, asked for by fractions adding up to 1
    assert split_world_ids(10, 0.0, 1.0) == {"train": [], "val": [], "test": list(range(10))}
    assert split_world_ids(10, 0.2, 0.8) == {"train": [], "val": [0, 1], "test": list(range(2, 10))}
    assert not set(s["train"]) & set(s["test"]) and not set(s["val"]) & set(s["test"])


def test_augment_group():
    rng = np.random.default_rng(0)
    c = rng.integers(0, 3, (23, 64, 64), dtype=np.uint8)
    assert np.array_equal(augment(c, 4, False), c)
    assert np.array_equal(augment(augment(c, 1, False), 3, False), c)
    assert np.array_equal(augment(augment(c, 0, True), 0, True), c)
    outs = {augment(c, k, f).tobytes() for k in range(4) for f in (False, True)}
    assert len(outs) == 8
    # rotation maps x to y: the voxel at (x=5, y=0) moves to (x=63, y=5) under k=1 (x -> y, y -> -x)
    one = np.zeros((23, 64, 64), np.uint8)
    one[3, 5, 0] = 2
    r = augment(one, 1, False)
    assert r[3, 63, 5] == 2
    # batches: the same transform on every cube
    batch = np.stack([c, one])
    assert np.array_equal(augment(batch, 2, True)[1], augment(one, 2, True))
    with pytest.raises(DataError):
        augment(np.zeros((4, 4)), 1, False)


@pytest.mark.slow
@pytest.mark.integration
def test_workers_do_not_change_output(tmp_path):
    params = DatasetParams(cubes_per_world=3, max_poses=4, lidar_columns=128, fc_candidates=4)
    generate(tmp_path / "a", 3, seed=9, params=params, workers=1, progress=False)
    generate(tmp_path / "b", 3, seed=9, params=params, workers=2, progress=False)
    for split in ("train", "val", "test"):
        a, b = load_split(tmp_path / "a", split), load_split(tmp_path / "b", split)
        assert all(np.array_equal(a[k], b[k]) for k in a)
