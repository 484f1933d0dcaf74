"""``occdiff bench engine``: per-step latency and per-sample throughput of the engine by batch size.

For each preset (random-init weights are fine for timing) or a model directory, and each batch size
``B``, the engine runs ``B`` one-sample jobs with random observations (about 60% of the cube unknown)
for ``--steps`` steps, ``--repeats`` times after a warm-up. Side by side, in the same process, the
plain diffusers loop (``UNet2DModel`` + ``DDPMScheduler``, ``torch.inference_mode``, no inpainting)
runs on a copy of the same weights: the baseline the engine is held to (its numbers:
``bench/results/engine.md``, "The baseline").

Engine precisions (``--precision fp32,bf16``) run side by side too. Reported per batch size: median
per-step latency, per-sample-step time, samples per second at the
model's default step count, and achieved GFLOP/s (GFLOP per one-cube forward counted with
``torch.utils.flop_counter``: multiply-adds count two). The JSON also records the machine (platform,
CPU, thread count, library versions, load average before and after).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path
from typing import Any

from occdiff.bench import module_main, write_json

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
    parser.add_argument("--compile", nargs="?", const="on", default="off", choices=("off", "on", "off,on"),
                        help="torch.compile the U-Net: on, off (default), or off,on to time both side by side "
                             "(the compiled engine's tables are keyed PRECISION+compile)")
    parser.add_argument("--precision", default="",
                        help="comma-separated engine precisions to time side by side: fp32, bf16 "
                             "(default: fp32 on CPU, bf16 autocast on CUDA)")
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


def _plain_loop(unet: Any, card: Any, batch: int, steps: int, device: Any) -> tuple[float, float]:
    """Seconds for one run of the plain diffusers DDPM loop (the baseline in bench/results/engine.md): no inpainting."""
    import torch
    from diffusers import DDPMScheduler

    nz, nx, ny = card.cube_geometry.shape
    extra = unet.config.in_channels - nz  # zero masks for a conditioned model
    sched = DDPMScheduler.from_config(card.scheduler)
    sched.set_timesteps(steps)
    x = torch.randn(batch, nz, nx, ny, device=device)
    start, cpu = time.perf_counter(), time.process_time()
    with torch.inference_mode():
        for t in sched.timesteps:
            inp = torch.cat([x, torch.zeros(batch, extra, nx, ny, device=device)], 1) if extra else x
            out = unet(inp, t).sample
            x = sched.step(out, t, x).prev_sample
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter() - start, time.process_time() - cpu


def _engine_run(engine: Any, jobs: list[Any]) -> tuple[float, float]:
    """(wall, process CPU) seconds of one engine batch."""
    start, cpu = time.perf_counter(), time.process_time()
    engine.run(jobs)  # returns host arrays: the device work is done
    return time.perf_counter() - start, time.process_time() - cpu


def bench_engine(*, presets: list[str], model_dir: Path | None = None, model_type: str = "unconditional",
                 batches: list[int], steps: int, repeats: int = 3, sampler: str = "ddpm",
                 baseline_batches: list[int] | None = None, device: str = "auto",
                 threads: int | None = None, compile: bool | tuple[bool, ...] = False,
                 precisions: list[str] | None = None) -> dict[str, Any]:
    """Time the engine (and the plain loop) for each preset or the model; returns the JSON-ready results.

    Every case (preset x engine precision x compiled or not, or plain loop x batch size) is warmed up once
    (its time, compilation included, is recorded as ``warmup_s``), then the repeats run round-robin over all
    cases, so a burst of load from other processes on a shared machine hits every case alike. ``compile``:
    one setting, or several to time side by side.
    """
    import copy

    import torch

    from occdiff.model.devices import configure_threads, describe_machine, resolve_precision, select_device
    from occdiff.model.unet import build_unet, count_parameters, load_model, make_card
    from occdiff.server.engine import Engine
    from occdiff.shared.progress import progress_bar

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
    results: dict[str, Any] = {"presets": {}}
    precisions = [resolve_precision(dev, p) for p in precisions] if precisions else [resolve_precision(dev, "auto")]
    compiles = (compile,) if isinstance(compile, bool) else tuple(compile)
    variants = [(p + ("+compile" if c else ""), p, c) for p in precisions for c in compiles]
    cases: list[tuple[str, str, int, Any, Any]] = []  # (preset, precision | "baseline", batch, timed run, warm-up)
    for preset, unet, card in models:
        geo = card.cube_geometry
        gflop = _gflop_per_forward(unet, geo.shape)
        results["presets"][preset] = {
            "model_id": card.model_id, "model_type": card.model_type, "parameters": count_parameters(unet),
            "gflop_per_forward": round(gflop, 3), "geometry": geo.to_dict(),
            "engine": {label: {} for label, _, _ in variants}, "baseline": {},
        }
        plain = copy.deepcopy(unet).eval().to(dev)
        for label, precision, compiled in variants:
            engine = Engine(copy.deepcopy(unet), card, device=dev, threads=threads, compile=compiled,
                            max_batch_samples=max(batches), precision=precision)  # type: ignore[arg-type]
            for b in batches:
                jobs, warm = _random_jobs(geo, b, steps, sampler, 1000 * b), _random_jobs(geo, b, 1, sampler, 7)
                cases.append((preset, label, b, lambda e=engine, j=jobs: _engine_run(e, j),
                              lambda e=engine, j=warm: _engine_run(e, j)))
        for b in base_batches:
            cases.append((preset, "baseline", b, lambda u=plain, c=card, b=b: _plain_loop(u, c, b, steps, dev),
                          lambda u=plain, c=card, b=b: _plain_loop(u, c, b, 1, dev)))
    runs: dict[int, list[tuple[float, float]]] = {i: [] for i in range(len(cases))}
    warmup: dict[int, float] = {}
    with progress_bar(total=len(cases) * (repeats + 1), desc="bench engine", unit="run") as bar:
        for i, (preset, kind, b, _timed, warm) in enumerate(cases):
            bar.set_postfix_str(f"warm-up {preset} {kind} b={b}")
            t0 = time.perf_counter()
            warm()
            warmup[i] = time.perf_counter() - t0
            bar.update(1)
        for r in range(repeats):
            for i, (preset, kind, b, timed, _warm) in enumerate(cases):
                bar.set_postfix_str(f"repeat {r + 1} {preset} {kind} b={b}")
                runs[i].append(timed())
                bar.update(1)
    for i, (preset, kind, b, _timed, _warm) in enumerate(cases):
        entry = results["presets"][preset]
        card = next(c for p, _, c in models if p == preset)
        table = entry["baseline"] if kind == "baseline" else entry["engine"][kind]
        table[str(b)] = _summary(runs[i], b, steps, entry["gflop_per_forward"], card.default_steps)
        table[str(b)]["warmup_s"] = round(warmup[i], 3)
    for entry in results["presets"].values():
        entry["ratios"] = _ratios(entry)
    results.update(steps=steps, repeats=repeats, sampler=sampler, batches=batches,
                   compile=compiles[0] if len(compiles) == 1 else list(compiles), precisions=precisions,
                   machine={**describe_machine(dev), "loadavg_before": [round(v, 2) for v in load_before],
                            "loadavg_after": [round(v, 2) for v in os.getloadavg()]})
    return results


def _summary(timed: list[tuple[float, float]], batch: int, steps: int, gflop: float,
             default_steps: int) -> dict[str, Any]:
    runs = [w for w, _ in timed]
    step_s = statistics.median(runs) / steps
    return {
        # process CPU time per step: on a shared machine, with one thread, the least disturbed figure
        "cpu_step_ms": round(statistics.median(c for _, c in timed) / steps * 1000, 2),
        "step_ms": round(step_s * 1000, 2),
        "step_ms_min": round(min(runs) / steps * 1000, 2),
        "step_ms_runs": [round(r / steps * 1000, 2) for r in runs],
        "sample_step_ms": round(step_s * 1000 / batch, 2),
        "samples_per_s": round(batch / (step_s * default_steps), 3),
        "samples_per_s_steps": default_steps,
        "achieved_gflops": round(gflop * batch / step_s, 1),
    }


def _ratios(entry: dict[str, Any]) -> dict[str, float]:
    """Per precision: per-sample throughput of each batch size over batch 1, and plain-loop time over
    engine time (> 1: the engine is faster), from median wall times, from the fastest runs (``_best``)
    and from median process CPU times (``_cpu_time``)."""
    out: dict[str, float] = {}
    base = entry["baseline"]
    for precision, b in entry["engine"].items():
        for stat, suffix in (("step_ms", ""), ("step_ms_min", "_best"), ("cpu_step_ms", "_cpu_time")):
            if "1" in b:
                for k, v in b.items():
                    if k != "1":
                        out[f"{precision}_throughput_b{k}_over_b1{suffix}"] = round(
                            b["1"][stat] * int(k) / v[stat], 3)
            for k, v in base.items():
                if k in b:
                    out[f"{precision}_plain_over_engine_b{k}{suffix}"] = round(v[stat] / b[k][stat], 3)
            plain = entry["engine"].get(precision.removesuffix("+compile"))
            if precision.endswith("+compile") and plain is not None:
                for k, v in b.items():
                    if k in plain:  # > 1: compiled is faster
                        out[f"{precision}_speedup_b{k}{suffix}"] = round(plain[k][stat] / v[stat], 3)
    return out


def run(args: argparse.Namespace) -> int:
    from occdiff.shared.errors import FieldValueError

    if args.steps < 1 or args.repeats < 1:
        raise FieldValueError("--steps and --repeats must be >= 1", field="steps")
    presets = [p.strip() for p in args.preset.split(",") if p.strip()]
    results = bench_engine(presets=presets, model_dir=args.model, model_type=args.model_type, batches=args.batch,
                           steps=args.steps, repeats=args.repeats, sampler=args.sampler,
                           baseline_batches=[] if args.no_baseline else args.baseline_batch, device=args.device,
                           threads=args.threads, compile=tuple(v == "on" for v in args.compile.split(",")),
                           precisions=[p.strip() for p in args.precision.split(",") if p.strip()] or None)
    for preset, e in results["presets"].items():
        print(f"{preset}: {e['parameters']:,} parameters, {e['gflop_per_forward']:.1f} GFLOP per forward")
        tables = [(f"engine {p}", t) for p, t in e["engine"].items()] + [("plain loop", e["baseline"])]
        for name, table in tables:
            for b, s in table.items():
                print(f"  {name:11s} batch {b:>3}: {s['step_ms']:9.1f} ms/step (min {s['step_ms_min']:.1f}, "
                      f"CPU {s['cpu_step_ms']:.1f})  "
                      f"{s['sample_step_ms']:8.1f} ms/sample-step  {s['samples_per_s']:8.3f} samples/s "
                      f"@{s['samples_per_s_steps']} steps  {s['achieved_gflops']:8.1f} GFLOP/s")
        for k, v in e["ratios"].items():
            print(f"  {k}: {v}")
    if args.json is not None:
        write_json(args.json, results, indent=2, end="\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(module_main(add_arguments, run, (__doc__ or "").splitlines()[0]))
