"""Table I on this machine: model size, one diffusion step, full inference, end to end; the wire cost.

Per row (a preset with random-init weights, or the model given):

- ``params``: trainable parameters of the U-Net;
- ``step_s``: median duration of one diffusion step (U-Net forward + scheduler step + inpainting
  paste) at batch 1, from the step callbacks of the timed full inferences;
- ``inference_s``: median of ``timing_repeats`` full inferences of one sample, ``timing_steps``
  DDPM steps, through :class:`occdiff.server.engine.Engine` (the paper's "Full Inference");
- ``per_sample_batch_s``: one batched inference of ``timing_batch`` samples divided by the batch
  (what a server answering several robots achieves per sample);
- ``end_to_end``: the whole path of one robot request against a real server on loopback
  (in-process ``occdiff serve``: engine, batcher, uvicorn HTTP and a Zenoh router session): cutting
  the cube out of a real map (:meth:`OccupancyMap.extract_cube`), the request over Zenoh (HTTP if
  Zenoh fails), the server's queue and inference, decoding, and the PMM merge into the map; each
  part's median, ``transport_s`` being the round trip less the server's queued and compute time
  (``end_to_end_default``: the same at the model card's default step count, when that differs).

The wire section times occdiff's msgpack request (bit-planes) against a re-creation of the
prototype's format (numpy ``array2string`` inside JSON), on the same cube.
"""

from __future__ import annotations

import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from occdiff.eval.paper.plan import PaperPlan

__all__ = ["resolve_timing_model", "time_engine", "time_end_to_end", "time_table_i", "time_wire", "timing_map"]


def _median(v: list[float]) -> float | None:
    return float(statistics.median(v)) if v else None


def resolve_timing_model(entry: str, model_dir: Path, workdir: Path, *, seed: int) -> tuple[Path, dict[str, Any]]:
    """The model directory of one Table I row and a description (``weights``: trained / random init).

    ``entry`` is ``"model"`` (the given model) or a preset; a preset equal to the model's own uses the
    model, any other gets random-init unconditional weights (the paper's model type) saved to ``workdir``.
    """
    import torch

    from occdiff.model.unet import build_unet, make_card, read_card, save_model

    card = read_card(model_dir)
    if entry == "model" or entry == card.preset:
        return model_dir, {"row": entry, "preset": card.preset, "model_type": card.model_type,
                           "weights": f"trained ({card.model_id})", "model_dir": str(model_dir)}
    torch.manual_seed(seed)
    unet = build_unet(entry, model_type="unconditional", geometry=card.cube_geometry)
    rand_card = make_card(f"random-{entry}", entry, model_type="unconditional", geometry=card.cube_geometry)
    path = save_model(workdir / f"random-{entry}", unet, rand_card)
    return path, {"row": entry, "preset": entry, "model_type": "unconditional",
                  "weights": "random init (timing only)", "model_dir": None}


def timing_map(geometry: Any, *, scans: int = 3, columns: int = 1024, seed: int = 0) -> tuple[Any, list[Any]]:
    """A real map to cut end-to-end cubes from: the first ``scans`` of env2, and the sensor positions."""
    from occdiff.client.mapping import OccupancyMap
    from occdiff.client.scans import LidarSettings, SimulatedSource
    from occdiff.sim.buildings import make_world

    src = SimulatedSource(make_world("env2"), LidarSettings(columns=columns, seed=seed), max_frames=scans)
    m = OccupancyMap(geometry.voxel_size)
    origins = []
    for f in src:
        m.insert_scan(f.points, f.origin)
        origins.append(f.origin)
    return m, origins


def time_engine(engine: Any, *, steps: int, repeats: int, batch: int) -> dict[str, Any]:
    """Full inference (batch 1) and per-step times; a batched inference when ``batch`` > 1."""
    from occdiff.server.jobs import Job

    shape = engine.geometry.shape
    rng = np.random.default_rng(0)
    r = rng.random(shape)
    occ, free = r < 0.05, (r >= 0.05) & (r < 0.40)  # ~60% unknown, like an RC cube
    engine.run([Job(occupied=occ, free=free, n_samples=1, steps=min(2, steps), sampler="ddpm", seed=0)])  # warm-up
    totals: list[float] = []
    step_times: list[float] = []
    for k in range(repeats):
        marks = [time.perf_counter()]
        engine.run([Job(occupied=occ, free=free, n_samples=1, steps=steps, sampler="ddpm", seed=k + 1)],
                   on_step=lambda _i, m=marks: m.append(time.perf_counter()))
        totals.append(time.perf_counter() - marks[0])
        step_times.extend(b - a for a, b in zip(marks, marks[1:], strict=False))
    out: dict[str, Any] = {"steps": steps, "repeats": repeats, "inference_s": _median(totals),
                           "inference_all_s": [round(t, 4) for t in totals], "step_s": _median(step_times)}
    if engine.default_steps != steps:  # the model's own operating point, when it is not the paper's 30 steps
        t = time.perf_counter()
        engine.run([Job(occupied=occ, free=free, n_samples=1, steps=engine.default_steps, sampler="ddpm", seed=99)])
        out["default_steps"] = engine.default_steps
        out["default_steps_inference_s"] = time.perf_counter() - t
    if batch > 1:
        jobs = [Job(occupied=occ, free=free, n_samples=1, steps=steps, sampler="ddpm", seed=100 + i)
                for i in range(batch)]
        t = time.perf_counter()
        engine.run(jobs)
        out["batch"] = batch
        out["per_sample_batch_s"] = (time.perf_counter() - t) / batch
    return out


def time_end_to_end(client: Any, occupancy_map: Any, centres: list[Any], geometry: Any, *, steps: int,
                    requests: int, warmup: bool = True, timeout_s: float = 900.0) -> dict[str, Any]:
    """Cut -> request -> queue -> inference -> response -> merge, ``requests`` times (after one warm-up
    request unless ``warmup`` is False)."""
    parts: dict[str, list[float]] = {k: [] for k in ("cut_s", "roundtrip_s", "queued_s", "compute_s",
                                                     "transport_s", "merge_s", "total_s")}
    transports: list[str] = []
    first = 0 if warmup else 1
    for i in range(first, requests + 1):
        centre = centres[i % len(centres)]
        results: list[Any] = []
        t0 = time.perf_counter()
        cube, origin = occupancy_map.extract_cube(centre, geometry, view="sensor")
        t1 = time.perf_counter()
        fut = client.submit_cube(cube, origin, geometry=geometry, n_samples=1, steps=steps, sampler="ddpm",
                                 seed=1000 + i, deadline_s=timeout_s, callback=results.append)
        resp = fut.result(timeout=timeout_s + 5)
        t2 = time.perf_counter()
        occupancy_map.merge(origin, geometry, resp.occupied(), method="pmm")
        t3 = time.perf_counter()
        if i == 0:
            continue  # warm-up: first-use costs of the sessions and kernels
        tm = resp.timings
        parts["cut_s"].append(t1 - t0)
        parts["roundtrip_s"].append(t2 - t1)
        parts["queued_s"].append(tm.queued_s)
        parts["compute_s"].append(tm.compute_s)
        parts["transport_s"].append(max(0.0, (t2 - t1) - tm.queued_s - tm.compute_s))
        parts["merge_s"].append(t3 - t2)
        parts["total_s"].append(t3 - t0)
        deadline = time.monotonic() + 2.0
        while not results and time.monotonic() < deadline:  # the callback runs on the client's thread
            time.sleep(0.001)
        transports.append(results[0].transport if results else "unknown")
    out: dict[str, Any] = {k: _median(v) for k, v in parts.items()}
    out["requests"] = requests
    out["transports"] = sorted(set(transports))
    return out


def time_wire(geometry: Any, occupancy_map: Any, centre: Any, *, repeats: int = 3) -> dict[str, Any]:
    """occdiff's msgpack request vs the prototype's JSON-of-``array2string`` on one real cube."""
    import sys

    from occdiff.shared.protocol import PredictRequest, decode, encode

    cube, origin = occupancy_map.extract_cube(centre, geometry, view="sensor")
    enc_t, dec_t, size = [], [], 0
    for i in range(repeats):
        t = time.perf_counter()
        req = PredictRequest.from_cube(cube, request_id=f"wire-{i}", robot_id="paper-eval", geometry=geometry,
                                       origin=origin, n_samples=3)
        data = encode(req)
        enc_t.append(time.perf_counter() - t)
        t = time.perf_counter()
        decode(data, expect=PredictRequest)
        dec_t.append(time.perf_counter() - t)
        size = len(data)
    proto_t, proto_size = [], 0
    values = np.where(cube == 2, 1.0, np.where(cube == 1, -1.0, 0.0)).astype(np.float32)  # occupied / free / unknown
    for _ in range(repeats):
        t = time.perf_counter()
        text = json.dumps({"input": np.array2string(values, threshold=sys.maxsize, separator=",")})
        proto_t.append(time.perf_counter() - t)
        proto_size = len(text.encode())
    return {"msgpack_encode_s": _median(enc_t), "msgpack_decode_s": _median(dec_t), "msgpack_bytes": size,
            "prototype_style_encode_s": _median(proto_t), "prototype_style_bytes": proto_size,
            "cube": list(geometry.shape)}


def time_table_i(plan: PaperPlan, model_dir: Path, *, threads: int, seed: int, shared_server: Any,
                 shared_client: Any, progress: bool = True) -> dict[str, Any]:
    """Every Table I row of ``plan`` (see the module docstring) and the wire costs.

    ``shared_server`` / ``shared_client``: the server already serving ``model_dir`` and a client of it
    (reused for the model's row; other rows start their own in-process server).
    """
    from occdiff.client.transports import ClientConfig, PredictionClient
    from occdiff.model.unet import count_parameters, load_model
    from occdiff.server.engine import Engine
    from occdiff.testing import InProcessServer

    card_geo = shared_server.engine.geometry
    m, origins = timing_map(card_geo, seed=seed)
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="occdiff-paper-timing-") as tmp:
        for entry in plan.timing_presets:
            t_row = time.monotonic()
            path, desc = resolve_timing_model(entry, model_dir, Path(tmp), seed=seed)
            if progress:
                print(f"occdiff eval paper: Table I row {entry!r} ({desc['weights']}) ...", flush=True)
            unet, card = load_model(path)
            row: dict[str, Any] = {**desc, "params": count_parameters(unet)}
            batch = plan.timing_batch if card.preset != "paper" else 0  # 101M params: far too slow on a CPU to batch
            engine = Engine(unet, card, device="cpu", threads=threads, max_batch_samples=max(1, batch))
            # the paper preset is slow on a CPU (bench/results/runtimes.md): one timed repeat
            repeats = 1 if card.preset == "paper" else plan.timing_repeats
            row.update(time_engine(engine, steps=plan.timing_steps, repeats=repeats, batch=batch))
            del engine, unet
            if path == model_dir:
                row["end_to_end"] = time_end_to_end(shared_client, m, origins, card_geo, steps=plan.timing_steps,
                                                    requests=plan.e2e_requests)
                if card.default_steps != plan.timing_steps:  # and at the model's own operating point
                    row["end_to_end_default"] = time_end_to_end(shared_client, m, origins, card_geo,
                                                                steps=card.default_steps, requests=plan.e2e_requests)
                    row["end_to_end_default"]["steps"] = card.default_steps
            else:
                with InProcessServer(path, threads=threads, max_batch_samples=1, max_queue_samples=8,
                                     server_id=f"paper-timing-{entry}") as srv:
                    ccfg = ClientConfig(robot_id="paper-timing", zenoh=(srv.zenoh_endpoint,), http=(srv.http_url,),
                                        deadline_s=900.0)
                    with PredictionClient(ccfg) as client:
                        # the paper preset: one request (slow on a CPU); the server warmed its engine up at start
                        big = card.preset == "paper"
                        row["end_to_end"] = time_end_to_end(client, m, origins, card_geo, steps=plan.timing_steps,
                                                            requests=1 if big else plan.e2e_requests,
                                                            warmup=not big)
            row["wall_s"] = round(time.monotonic() - t_row, 1)
            rows.append(row)
    return {"rows": rows, "threads": threads, "wire": time_wire(card_geo, m, origins[-1])}
