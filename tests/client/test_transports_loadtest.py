"""The load-test tool: synthetic cubes, response checks, and a short run over real Zenoh against an
echo server (the real server's load tests are in tests/integration/test_client_server.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import zenoh
from msgspec.structs import replace
from transport_fakes import GEOMETRY, EchoServer, echo_response, free_port, make_request, router_config

from occdiff.cli import main
from occdiff.client.loadtest import LoadConfig, latency_summary, room_cube, run_loadtest, verify_response
from occdiff.shared.cube import DEFAULT_GEOMETRY, FREE, OCCUPIED, UNKNOWN, pack_mask
from occdiff.shared.errors import ConfigError
from occdiff.shared.protocol import ErrorReply


@pytest.mark.parametrize("geometry", [DEFAULT_GEOMETRY, GEOMETRY])
def test_room_cubes_are_plausible(geometry):
    rng = np.random.default_rng(3)
    for _ in range(4):
        cube = room_cube(rng, geometry)
        assert cube.shape == geometry.shape and cube.dtype == np.uint8
        assert set(np.unique(cube)) <= {UNKNOWN, FREE, OCCUPIED}
        nz, nx, ny = geometry.shape
        # the sensor's own column is observed, and the floor under it is occupied
        col = cube[:, nx // 2, ny // 2]
        assert (col == OCCUPIED).any() and (col == FREE).any()
    if geometry is DEFAULT_GEOMETRY:
        unknown = np.mean([(room_cube(rng, geometry) == UNKNOWN).mean() for _ in range(8)])
        assert 0.4 < unknown < 0.95  # most of a robot-centric cube is unseen (docs/training.md: 63 %)


def test_verify_response_names_each_problem():
    req = make_request(0, n_samples=2)
    good = echo_response(req)
    assert verify_response(req, good) == []
    assert verify_response(req, replace(good, request_id="other")) == ["request_id"]
    assert verify_response(req, replace(good, origin=(9, 9, 9))) == ["origin"]
    assert verify_response(req, replace(good, samples=good.samples[:1])) == ["samples"]
    cube = req.cube()
    lost_obs = np.stack([np.zeros(GEOMETRY.shape, bool)] * 2)
    assert "observed_occupied" in verify_response(req, replace(good, samples=tuple(pack_mask(m) for m in lost_obs)))
    filled = np.stack([cube != UNKNOWN] * 2)  # marks observed free voxels occupied
    assert "observed_free" in verify_response(req, replace(good, samples=tuple(pack_mask(m) for m in filled)))


def test_latency_summary_and_config_checks():
    s = latency_summary([0.1] * 98 + [1.0, 2.0])
    assert s["n"] == 100 and s["p50"] == pytest.approx(0.1) and s["max"] == 2.0 and 0.1 < s["p99"] <= 2.0
    assert latency_summary([])["p99"] is None
    with pytest.raises(ConfigError):
        LoadConfig()
    with pytest.raises(ConfigError):
        LoadConfig(url="http://x", zenoh="tcp/127.0.0.1:1")
    with pytest.raises(ConfigError, match="robots"):
        LoadConfig(url="http://x", robots=0)


@pytest.mark.integration
def test_short_run_over_zenoh_checks_every_response(tmp_path):
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    model = {"model_id": "echo", "geometry": GEOMETRY.to_dict()}
    calls = {"n": 0}

    def sometimes_wrong(req):
        calls["n"] += 1
        if calls["n"] == 5:  # one answer that drops an observed voxel: must be caught
            return replace(echo_response(req), samples=tuple(pack_mask(np.zeros(GEOMETRY.shape, bool))
                                                             for _ in range(req.n_samples)))
        return echo_response(req)

    with zenoh.open(router_config(port)), EchoServer(endpoint, "s1", model=model, behavior=sometimes_wrong):
        out = tmp_path / "load.json"
        rc = main(["loadtest", "--zenoh", endpoint, "--robots", "3", "--duration", "1.5", "--rate", "8",
                   "--samples", "2", "--json", str(out), "--no-progress"])
        report = json.loads(out.read_text())
        assert (tmp_path / "load.png").stat().st_size > 1000
        closed = run_loadtest(LoadConfig(zenoh=endpoint, robots=2, duration_s=1.0, rate=0, in_flight=2,
                                         progress=False))
    assert rc == 1  # one mismatched response fails the run
    assert report["mismatched"] == 1 and report["mismatch_kinds"] == {"observed_occupied": 1}
    assert report["lost"] == 0 and report["errors"] == {} and report["transports_used"] == {"zenoh": report["ok"]}
    assert 15 <= report["submitted"] <= 40 and report["ok"] == report["submitted"]
    assert report["latency_s"]["p99"] < 0.5 and report["model"]["model_id"] == "echo"
    assert report["rss_mb"]["client"]["max"] > 10
    assert closed["lost"] == 0 and closed["mismatched"] == 0 and closed["ok"] >= 5, closed["errors"]


@pytest.mark.slow
@pytest.mark.integration
def test_closed_loop_robots_wait_out_retry_after():
    """A server that sheds every request but each robot's first: robots that honour Retry-After (0.4 s)
    send a few times a second; robots that ignore it resend at once, as fast as the answers come."""
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    model = {"model_id": "echo", "geometry": GEOMETRY.to_dict()}
    seen: set[str] = set()

    def shed_after_first(req):
        if req.robot_id in seen:
            return ErrorReply("overloaded", "queue full", request_id=req.request_id, robot_id=req.robot_id,
                              retry_after_s=0.4)
        seen.add(req.robot_id)
        return echo_response(req)

    with zenoh.open(router_config(port)), EchoServer(endpoint, "s1", model=model, behavior=shed_after_first):
        polite = run_loadtest(LoadConfig(zenoh=endpoint, robots=2, duration_s=2.0, rate=0, progress=False,
                                         robot_prefix="polite"))
        storm = run_loadtest(LoadConfig(zenoh=endpoint, robots=2, duration_s=2.0, rate=0, progress=False,
                                        robot_prefix="storm", honour_retry_after=False))
    for r in (polite, storm):
        assert r["ok"] == 2 and r["lost"] == 0 and r["shed"] == r["submitted"] - 2
    # 2 robots x 2 s / 0.4 s: about 10 sends each way, and every shed reply was waited out
    assert 6 <= polite["submitted"] <= 14 and polite["backoffs"] == polite["shed"]
    assert polite["backoff_s"] == pytest.approx(0.4 * polite["backoffs"])
    assert storm["backoffs"] == 0 and storm["submitted"] > 5 * polite["submitted"]
