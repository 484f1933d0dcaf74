"""``occdiff data generate`` / ``info`` through the real CLI entry point."""

from __future__ import annotations

import json

import numpy as np

from occdiff.cli import main
from occdiff.sim import load_split, make_world


def test_generate_and_info(tmp_path, capsys):
    out = tmp_path / "d"
    rc = main(["data", "generate", "--worlds", "3", "--out", str(out), "--seed", "2", "--cubes-per-world", "3",
               "--max-poses", "3", "--glass", "0.2,0.5", "--pose-noise", "0.02,0.05",
               "--angle-noise", "0.5", "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "train: 1 worlds, 3 cubes" in text
    m = json.loads((out / "manifest.json").read_text())
    assert m["params"]["glass"] == [0.2, 0.5]
    assert m["params"]["pose_noise"] == [0.02, 0.05] and m["params"]["angle_noise"] == [0.5, 0.5]
    assert m["params"]["cubes_per_world"] == 3 and m["splits"]["test"]["world_seeds"] == [2_000_002]
    assert load_split(out, "val")["truth"].shape == (3, 23, 64, 64)
    assert main(["data", "info", str(out)]) == 0
    assert "test : 1 worlds" in capsys.readouterr().out
    # a second run into the same directory is refused with one readable line, exit status 2
    assert main(["data", "generate", "--worlds", "3", "--out", str(out), "--no-progress"]) == 2
    assert "already holds a dataset" in capsys.readouterr().err
    assert main(["data", "info", str(tmp_path)]) == 2


def test_lazy_package_exports():
    w = make_world("env2")
    assert w.name == "env2" and np.asarray(w.bounds).shape == (2, 3)
