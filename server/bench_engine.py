"""``occdiff bench engine``: per-step latency and per-sample throughput of the engine by batch size.

For each preset (random-init weights are fine for timing) or a model directory, and each batch size
``B``, the engine runs ``B`` one-sample jobs with random observations (about 60% of the cube unknown)
for ``--steps`` steps, ``--repeats`` times after a warm-up. Side by side, in the same process, the
plain diffusers loop (``UNet2DModel`` + ``DDPMScheduler``, ``torch.inference_mode``, no inpainting)
runs on a copy of the same weights: the baseline DESIGN.md measured (568 ms per step at batch 1 for
``paper`` on a 2-core CPU).

Reported per batch size: median per-step latency, per-sample-step time, samples per second at the
model's default step count, and achieved GFLOP/s (GFLOP per one-cube forward counted with
``torch.utils.flop_counter``: multiply-adds count two). The JSON also records the machine (platform,
CPU, thread count, library versions, load average before and after).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from pathlib import Path
from typing import Any

__all__ = ["add_arguments", "bench_engine", "run"]


def _ints(text: str) -> list[int]:
    try:
        vals = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from None
    if not vals or any(v < 1 for v in vals):
        raise argparse.ArgumentTypeError(f"expected positive integers, got {text!r}")
    return vals


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="cpu",
                        help="comma-separated presets to time side by side (paper, cpu, tiny); default cpu")
    parser.add_argument("--model", type=Path, default=None, help="time a model directory instead of presets")
    parser.add_argument("--model-type", default="unconditional", choices=("unconditional", "conditioned"))
    parser.add_argument("--batch", type=_ints, default=[1, 2, 4, 8, 16], help="batch sizes, e.g. 1,2,4,8,16")
    parser.add_argument("--steps", type=int, default=30, help="diffusion steps per timed run (default 30)")
    parser.add_argument("--repeats", type=int, default=3, help="timed runs per batch size (median reported)")
    parser.add_argument("--sampler", default="ddpm", choices=("ddpm", "ddim", "dpmsolver"))
    parser.add_argument("--baseline-batch", type=_ints, default=[1, 8],
                        help="batch sizes at which to time the plain diffusers loop too (default 1,8)")
    parser.add_argument("--no-baseline", action="store_true", help="skip the plain diffusers loop")
    parser.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:N")
    parser.add_argument("--threads", type=int, default=None, help="CPU threads (default: torch's default)")
    parser.add_argument("--compile", action="store_true", help="torch.compile the U-Net")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")


def _gflop_per_forward(unet: Any, shape: tuple[int, int, int]) -> float:
    """GFLOP of one one-cube forward, counted on a weightless (meta-device) copy of the network."""
    import torch
    from diffusers import UNet2DModel
    from torch.utils.flop_counter import FlopCounterMode

    with torch.device("meta"):
        shadow = UNet2DModel.from_config(unet.config)
        x = torch.zeros(1, unet.config.in_channels, shape[1], shape[2])
        with torch.inference_mode(), FlopCounterMode(display=False) as counter:
            shadow(x, torch.tensor(500))
    return counter.get_total_flops() / 1e9


def _random_jobs(geometry: Any, n: int, steps: int, sampler: str, seed: int) -> list[Any]:
    import numpy as np

    from occdiff.server.jobs import Job

    rng = np.random.default_rng(seed)
    jobs = []
    for i in range(n):
        r = rng.random(geometry.shape)
        jobs.append(Job(occupied=r < 0.05, free=(r >= 0.05) & (r < 0.40), n_samples=1, steps=steps,
                        sampler=sampler, seed=seed + i))
    return jobs


def _time_plain_loop(unet: Any, card: Any, batch: int, steps: int, repeats: int, device: Any) -> list[float]:
    """Seconds per run of the plain diffusers DDPM loop (what DESIGN.md measured), one entry per repeat."""
    import torch
    from diffusers import DDPMScheduler

    nz, nx, ny = card.cube_geometry.shape
    in_ch = unet.config.in_channels
    times = []
    for r in range(repeats + 1):  # the first run warms up
        sched = DDPMScheduler.from_config(card.scheduler)
        sched.set_timesteps(steps)
        x = torch.randn(batch, nz, nx, ny, device=device)
        start = time.perf_counter()
        with torch.inference_mode():
            for t in sched.timesteps:
                inp = x if in_ch == nz else torch.cat([x, torch.zeros(batch, in_ch - nz, nx, ny, device=device)], 1)
                out = unet(inp, t).sample
                x = sched.step(out, t, x).prev_sample
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        if r:
            times.append(time.perf_counter() - start)
    return times


def bench_engine(*, presets: list[str], model_dir: Path | None = None, model_type: str = "unconditional",
                 batches: list[int], steps: int, repeats: int = 3, sampler: str = "ddpm",
                 baseline_batches: list[int] | None = None, device: str = "auto",
                 threads: int | None = None, compile: bool = False) -> dict[str, Any]:
    """Time the engine (and the plain loop) for each preset or the model; returns the JSON-ready results."""
    import copy

    import torch
    from tqdm import tqdm

    from occdiff.server.devices import configure_threads, describe_machine, select_device
    from occdiff.server.engine import Engine
    from occdiff.server.model import build_unet, count_parameters, load_model, make_card

    dev = select_device(device)
    if dev.type == "cpu":
        configure_threads(threads)
    load_before = os.getloadavg()
    models: list[tuple[str, Any, Any]] = []
    if model_dir is not None:
        unet, card = load_model(model_dir)
        models.append((card.preset, unet, card))
    else:
        for preset in presets:
            torch.manual_seed(0)
            models.append((preset, build_unet(preset, model_type=model_type),
                           make_card(f"bench-{preset}", preset, model_type=model_type)))
    base_batches = sorted(set([1, 8] if baseline_batches is None else baseline_batches) & set(batches))
    total = sum(len(batches) + len(base_batches) for _ in models)
    results: dict[str, Any] = {"presets": {}}
    with tqdm(total=total, desc="bench engine", unit="run") as bar:
        for preset, unet, card in models:
            geo = card.cube_geometry
            plain = copy.deepcopy(unet).eval().to(dev)
            gflop = _gflop_per_forward(unet, geo.shape)
            entry: dict[str, Any] = {
                "model_id": card.model_id, "model_type": card.model_type, "parameters": count_parameters(unet),
                "gflop_per_forward": round(gflop, 3), "geometry": geo.to_dict(), "batches": {}, "baseline": {},
            }
            engine = Engine(unet, card, device=dev, threads=threads, compile=compile,
                            max_batch_samples=max(batches))
            for b in batches:
                bar.set_postfix_str(f"{preset} engine b={b}")
                jobs = _random_jobs(geo, b, steps, sampler, seed=1000 * b)
                engine.run(_random_jobs(geo, b, 1, sampler, seed=7))  # warm-up: one step at this batch size
                runs = []
                for _ in range(repeats):
                    start = time.perf_counter()
                    engine.run(jobs)
                    runs.append(time.perf_counter() - start)
                entry["batches"][str(b)] = _summary(runs, b, steps, gflop, card.default_steps)
                bar.update(1)
            for b in base_batches:
                bar.set_postfix_str(f"{preset} plain loop b={b}")
                runs = _time_plain_loop(plain, card, b, steps, repeats, dev)
                entry["baseline"][str(b)] = _summary(runs, b, steps, gflop, card.default_steps)
                bar.update(1)
            entry["ratios"] = _ratios(entry)
            results["presets"][preset] = entry
            del plain, engine
    results.update(steps=steps, repeats=repeats, sampler=sampler, batches=batches, compile=compile,
                   machine={**describe_machine(dev), "loadavg_before": [round(v, 2) for v in load_before],
                            "loadavg_after": [round(v, 2) for v in os.getloadavg()]})
    return results


def _summary(runs: list[float], batch: int, steps: int, gflop: float, default_steps: int) -> dict[str, Any]:
    step_s = statistics.median(runs) / steps
    return {
        "step_ms": round(step_s * 1000, 2),
        "step_ms_runs": [round(r / steps * 1000, 2) for r in runs],
        "sample_step_ms": round(step_s * 1000 / batch, 2),
        "samples_per_s": round(batch / (step_s * default_steps), 3),
        "samples_per_s_steps": default_steps,
        "achieved_gflops": round(gflop * batch / step_s, 1),
    }


def _ratios(entry: dict[str, Any]) -> dict[str, float]:
    out: dict[str, float] = {}
    b = entry["batches"]
    if "1" in b:
        for k, v in b.items():
            if k != "1":
                out[f"throughput_b{k}_over_b1"] = round(b["1"]["sample_step_ms"] / v["sample_step_ms"], 3)
    for k, v in entry["baseline"].items():
        if k in b:
            out[f"plain_over_engine_step_b{k}"] = round(v["step_ms"] / b[k]["step_ms"], 3)
    return out


def run(args: argparse.Namespace) -> int:
    from occdiff.shared.errors import FieldValueError

    if args.steps < 1 or args.repeats < 1:
        raise FieldValueError("--steps and --repeats must be >= 1", field="steps")
    presets = [p.strip() for p in args.preset.split(",") if p.strip()]
    results = bench_engine(presets=presets, model_dir=args.model, model_type=args.model_type, batches=args.batch,
                           steps=args.steps, repeats=args.repeats, sampler=args.sampler,
                           baseline_batches=[] if args.no_baseline else args.baseline_batch, device=args.device,
                           threads=args.threads, compile=args.compile)
    for preset, e in results["presets"].items():
        print(f"{preset}: {e['parameters']:,} parameters, {e['gflop_per_forward']:.1f} GFLOP per forward")
        for b, s in e["batches"].items():
            base = e["baseline"].get(b)
            extra = f"   plain loop {base['step_ms']:8.1f} ms" if base else ""
            print(f"  batch {b:>3}: {s['step_ms']:9.1f} ms/step  {s['sample_step_ms']:8.1f} ms/sample-step  "
                  f"{s['samples_per_s']:8.3f} samples/s @{s['samples_per_s_steps']}  "
                  f"{s['achieved_gflops']:8.1f} GFLOP/s{extra}")
        for k, v in e["ratios"].items():
            print(f"  {k}: {v}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
