"""``occdiff demo --quick``, the real command in a subprocess: an in-process server (engine, uvicorn,
Zenoh router) on loopback, the simulated robot through env2, and the report folder it writes.

Uses the shipped ``models/occdiff-cpu`` when it is there, else a tiny freshly initialised model
(the demo's machinery is the same; only the pictures' content differs)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("torch")

pytestmark = [pytest.mark.e2e, pytest.mark.integration, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "models" / "occdiff-cpu"
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    if (SHIPPED / "occdiff_model.json").is_file():
        return SHIPPED
    from occdiff.testing import save_untrained_model

    return save_untrained_model(tmp_path_factory.mktemp("models") / "tiny", model_id="tiny-demo")


def test_demo_quick_writes_the_report(model_dir, tmp_path):
    out = tmp_path / "demo-report"
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.run([sys.executable, "-m", "occdiff", "demo", "--quick", "--model", str(model_dir),
                           "--out", str(out)], capture_output=True, text=True, env=env, cwd=tmp_path, timeout=240)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert "occdiff demo: report in" in proc.stdout
    assert "demo env2" in proc.stderr  # the tqdm progress bar
    for name in ("README.md", "metrics.json", "timings.json", "predictions.json", "overview.png", "metrics.png",
                 "snapshot-00.png"):
        assert (out / name).is_file(), name
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == PNG and png.stat().st_size > 10_000
    m = json.loads((out / "metrics.json").read_text())
    assert m["source"] == "env2" and m["poses"] == 24 and m["merge"] == ["pmm", "osmm"]
    p = m["predictions"]
    assert p["ok"] >= 2 and p["by_kind"]["rc"]["ok"] >= 1 and p["by_kind"]["fc"]["ok"] >= 1
    assert p["ok"] + sum(p["failed"].values()) + p["unfinished"] == p["submitted"]
    assert set(p["transports"]) <= {"zenoh", "http"} and p["transports"]
    assert m["map"]["pmm"]["predicted_voxels"] > 0
    for region in ("explored", "explored_unobserved", "frontier", "frontier_unobserved"):
        assert set(m["final"][region]) == {"bl", "pmm", "osmm"}
    assert m["final"]["explored_unobserved"]["bl"]["recall"] == 0.0
    assert m["final"]["explored_unobserved"]["pmm"]["predicted"] > 0
    assert len(m["history"]) >= 4 and m["wall_s"] < 150
    timings = json.loads((out / "timings.json").read_text())
    assert len(timings["poses"]) == 24 and timings["summary_ms"]["insert"]["median"] > 0
    readme = (out / "README.md").read_text()
    assert "| explored | merged (PMM) |" in readme and "![overview](overview.png)" in readme
    assert "live 3D view: none; `--view rerun+save:run.rrd` records one (open it with `rerun run.rrd`)" in readme


def test_demo_without_a_model_says_what_to_do(tmp_path, capsys):
    from occdiff.cli import main

    assert main(["demo", "--quick", "--model", str(tmp_path / "missing"), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("occdiff demo: error:") and "missing" in err
    assert not (tmp_path / "r").exists()
