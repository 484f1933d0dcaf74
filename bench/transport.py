"""Transport benchmark: the server through HTTP and Zenoh against the engine called directly, side by
side in one run, on this machine.

Measures:

1. **Overhead** of one request (encode, send, queue, receive, decode) over HTTP and over Zenoh
   against ``engine.run`` on the same cube, 1 sample, ``--steps`` steps; rounds interleave
   direct / HTTP / Zenoh so drift hits all three alike. Target: median overhead <= 2 % of the
   direct prediction.
2. **Throughput** with ``--robots`` concurrent robots (closed loop, one request each in flight)
   against the engine's own batched throughput at the same batch size (``--batch``). Target >= 90 %.
3. **Overload**: open-loop offered load at ``--unloaded-fraction`` of the measured capacity, then at
   ``--overload`` x the capacity. Target: accepted p99 < 2 x unloaded p99, the rest shed, server
   RSS flat, nothing lost or mismatched.

The server runs as a real ``occdiff serve`` subprocess (uvicorn + a Zenoh router in the server
process); the engine baseline runs in this process while the server is idle. Both use
``--threads`` torch threads.

    python -m occdiff.bench.transport --json bench/results/transport-cpu.json
    python -m occdiff.bench.transport --preset tiny --quick --json /tmp/transport-tiny.json
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from occdiff.bench import module_main, write_json
from occdiff.shared.machine import describe_machine

SHIPPED = Path(__file__).resolve().parents[1] / "models" / "occdiff-cpu"




def model_dir(args: argparse.Namespace, tmp: Path) -> tuple[Path, str]:
    """The model to time and a description of where it came from."""
    if args.model is not None:
        return Path(args.model), f"given: {args.model}"
    if args.preset == "cpu" and SHIPPED.is_dir():
        return SHIPPED, f"shipped: {SHIPPED.relative_to(SHIPPED.parents[1])}"
    from occdiff.testing import save_untrained_model

    path = save_untrained_model(tmp / f"untrained-{args.preset}", preset=args.preset)
    return path, (f"untrained '{args.preset}' preset (random weights: same architecture and compute as a "
                  f"trained one; the shipped models/occdiff-cpu did not exist)")


def summary(xs: list[float]) -> dict[str, float]:
    arr = np.asarray(xs)
    return {"n": len(xs), "median": float(np.median(arr)), "min": float(arr.min()), "max": float(arr.max()),
            "mean": float(arr.mean())}


def overhead_rounds(engine: Any, http: Any, zp: Any, geometry: Any, args: argparse.Namespace) -> dict[str, Any]:
    from occdiff.client.loadtest import room_cube
    from occdiff.server.jobs import Job
    from occdiff.shared.cube import FREE, OCCUPIED
    from occdiff.shared.protocol import PredictRequest, decode, encode

    cube = room_cube(np.random.default_rng(1), geometry)
    job = Job(occupied=cube == OCCUPIED, free=cube == FREE, n_samples=1, steps=args.steps, sampler="ddpm", seed=7)
    times: dict[str, list[float]] = {"direct": [], "http": [], "zenoh": []}
    server_side: dict[str, list[float]] = {"http": [], "zenoh": []}
    server_compute: dict[str, list[float]] = {"http": [], "zenoh": []}
    engine.run([job])  # warm this process's engine
    for r in range(args.rounds):
        t = time.perf_counter()
        engine.run([job])
        times["direct"].append(time.perf_counter() - t)
        for name, pred in (("http", http), ("zenoh", zp)):
            req = PredictRequest.from_cube(cube, request_id=f"ovh-{name}-{r}", robot_id="bench", geometry=geometry,
                                           origin=(0, 0, 0), n_samples=1, steps=args.steps, sampler="ddpm", seed=7)
            t = time.perf_counter()
            resp = pred.submit(req, timeout_s=600).result(600)
            times[name].append(time.perf_counter() - t)
            server_side[name].append(resp.timings.queued_s + resp.timings.compute_s)
            server_compute[name].append(resp.timings.compute_s)
        print(f"  round {r + 1}/{args.rounds}: direct {times['direct'][-1]:.3f} s, http {times['http'][-1]:.3f} s, "
              f"zenoh {times['zenoh'][-1]:.3f} s", flush=True)
    # pure codec cost of one request and its response (both sides' encode + decode)
    req = PredictRequest.from_cube(cube, request_id="codec", robot_id="bench", geometry=geometry, origin=(0, 0, 0))
    t = time.perf_counter()
    for _ in range(50):
        decode(encode(req))
    codec_req = (time.perf_counter() - t) / 50
    d = statistics.median(times["direct"])
    out: dict[str, Any] = {"steps": args.steps, "direct_s": summary(times["direct"]),
                           "codec_request_roundtrip_s": codec_req, "request_bytes": len(encode(req))}
    for name in ("http", "zenoh"):
        e2e = statistics.median(times[name])
        # per round, paired with that round's direct call (the CPU is shared: drift cancels)
        paired = [t - dd for t, dd in zip(times[name], times["direct"], strict=True)]
        out[name] = {"e2e_s": summary(times[name]), "overhead_s_median": e2e - d,
                     "overhead_fraction": (e2e - d) / d,
                     "paired_overhead_fraction_median": statistics.median(paired) / d,
                     "outside_server_s_median": statistics.median(
                         [t - s for t, s in zip(times[name], server_side[name], strict=True)]),
                     # everything but the engine's own compute of this very request (queue wait,
                     # server decode/validate/encode, network, client encode/decode): robust to the
                     # run-to-run noise of the engine on a shared CPU
                     "non_compute_s_median": statistics.median(
                         [t - c for t, c in zip(times[name], server_compute[name], strict=True)]),
                     "server_compute_s": summary(server_compute[name])}
        out[name]["non_compute_fraction"] = out[name]["non_compute_s_median"] / d
    return out


def engine_throughput(engine: Any, geometry: Any, args: argparse.Namespace, batch: int | None = None) -> dict[str, Any]:
    from occdiff.client.loadtest import room_cube
    from occdiff.server.jobs import Job
    from occdiff.shared.cube import FREE, OCCUPIED

    batch = args.batch if batch is None else batch
    rng = np.random.default_rng(2)
    jobs = []
    for i in range(batch):
        c = room_cube(rng, geometry)
        jobs.append(Job(occupied=c == OCCUPIED, free=c == FREE, n_samples=1, steps=args.steps, sampler="ddpm",
                        seed=i))
    engine.run(jobs)  # warm at this batch size
    times = []
    for _ in range(args.batch_repeats):
        t = time.perf_counter()
        engine.run(jobs)
        times.append(time.perf_counter() - t)
    med = statistics.median(times)
    return {"batch_samples": batch, "steps": args.steps, "batch_s": summary(times),
            "samples_per_s": batch / med}


def save(report: dict[str, Any], path: Path) -> None:
    """Write what is measured so far (a long run that is cut short still leaves its numbers)."""
    write_json(path, report)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", default=None, help="model dir (default: models/occdiff-cpu if present)")
    parser.add_argument("--preset", default="cpu", help="preset of the untrained stand-in when no model is shipped")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads of the engine and the server (default 1: on a shared, busy CPU more "
                             "threads spin in OpenMP barriers; see bench/results/engine.md)")
    parser.add_argument("--rounds", type=int, default=5, help="overhead rounds (direct, HTTP, Zenoh each)")
    parser.add_argument("--robots", type=int, default=8)
    parser.add_argument("--batch", type=int, default=8, help="engine batch = server max batch samples")
    parser.add_argument("--batch-repeats", type=int, default=2)
    parser.add_argument("--engine-batches", default="1,2,3,4,8",
                        help="comma list of batch sizes to time the engine at besides --batch, so the server's "
                             "throughput can also be read against the engine's best batch size (empty: none)")
    parser.add_argument("--throughput-s", type=float, default=45.0, help="seconds of the 8-robot run per transport")
    parser.add_argument("--load-s", type=float, default=45.0, help="seconds of each open-loop run")
    parser.add_argument("--unloaded-fraction", type=float, default=0.5)
    parser.add_argument("--overload", type=float, default=4.0)
    parser.add_argument("--latency-budget-s", type=float, default=None,
                        help="the server's --latency-budget-s (default: off, queue bound alone)")
    parser.add_argument("--latency-budget", default=None, metavar="Nx|SECONDS|auto",
                        help="the server's --latency-budget (e.g. 4x: four full-batch compute times)")
    parser.add_argument("--precision", choices=("fp32", "bf16"), default="fp32",
                        help="U-Net precision of the engine baseline and the server (default fp32, the CPU default)")
    parser.add_argument("--skip", default="", help="comma list of phases to skip: overhead,throughput,overload")
    parser.add_argument("--deadline", type=float, default=180.0, help="per-request deadline in the load runs, s")
    parser.add_argument("--quick", action="store_true", help="short runs (for a smoke test)")
    parser.add_argument("--json", type=Path, required=True)


def run(args: argparse.Namespace) -> int:
    if args.quick:
        args.rounds, args.batch_repeats, args.throughput_s, args.load_s = 2, 1, 6.0, 6.0
    skip = set(filter(None, args.skip.split(",")))

    import torch

    torch.set_num_threads(args.threads)
    from occdiff.client.loadtest import LoadConfig, plot_report, run_loadtest
    from occdiff.client.transports import HttpPredictor
    from occdiff.client.transports.zenoh import ZenohPredictor
    from occdiff.server.engine import Engine
    from occdiff.testing import free_port, start_test_server

    report: dict[str, Any] = {"bench": "transport", "machine": {**describe_machine(("torch",)), "torch_threads": args.threads}, "args": {
        k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}}
    with tempfile.TemporaryDirectory(prefix="occdiff-bench-") as tmpd:
        tmp = Path(tmpd)
        mdir, origin = model_dir(args, tmp)
        report["model"] = {"dir": str(mdir), "origin": origin}
        print(f"model: {origin}", flush=True)
        engine = Engine.from_dir(mdir, device="cpu", threads=args.threads, max_batch_samples=args.batch,
                                 precision=args.precision)
        report["model"]["model_id"] = engine.model_id
        geometry = engine.geometry
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        srv = start_test_server(mdir, http_port=free_port(), zenoh_endpoint=endpoint, server_id="bench",
                                threads=args.threads, ready_timeout_s=600, log_dir=tmp / "serve",
                                extra_args=["--max-batch-samples", str(args.batch), "--precision", args.precision] + (
                                    ["--latency-budget-s", str(args.latency_budget_s)]
                                    if args.latency_budget_s else []) + (
                                    ["--latency-budget", args.latency_budget] if args.latency_budget else []))
        try:
            http = HttpPredictor(srv.url, timeout_s=600)
            zp = ZenohPredictor([endpoint], timeout_s=600)
            zp.wait_for_servers(1, timeout_s=30)
            report["server_model"] = dict(http.model_info().raw)
            if "overhead" not in skip:
                print("overhead: one request at a time", flush=True)
                report["overhead"] = ov = overhead_rounds(engine, http, zp, geometry, args)
                for name in ("http", "zenoh"):
                    print(f"  {name}: e2e - direct {ov[name]['overhead_s_median'] * 1e3:.1f} ms = "
                          f"{ov[name]['overhead_fraction'] * 100:.2f} %; e2e - server compute "
                          f"{ov[name]['non_compute_s_median'] * 1e3:.1f} ms = {ov[name]['non_compute_fraction'] * 100:.2f} % "
                          f"of {ov['direct_s']['median']:.3f} s", flush=True)
            http.close()
            zp.close()
            save(report, args.json)
            eng_tp = None
            if "throughput" not in skip or "overload" not in skip:
                print(f"engine batched throughput at batch {args.batch}", flush=True)
                report["engine_batched"] = eng_tp = engine_throughput(engine, geometry, args)
                print(f"  {eng_tp['samples_per_s']:.3f} samples/s", flush=True)
                sizes = sorted({int(v) for v in args.engine_batches.split(",") if v.strip()} - {args.batch})
                if sizes:
                    print(f"engine at batch sizes {sizes} (samples/s)", flush=True)
                    by = {str(args.batch): eng_tp}
                    for n in sizes:
                        by[str(n)] = engine_throughput(engine, geometry, args, n)
                        print(f"  batch {n}: {by[str(n)]['samples_per_s']:.3f}", flush=True)
                    report["engine_by_batch"] = dict(sorted(by.items(), key=lambda kv: int(kv[0])))
                    best = max(by.values(), key=lambda r: r["samples_per_s"])
                    report["engine_best"] = {"batch_samples": best["batch_samples"],
                                             "samples_per_s": best["samples_per_s"]}
            save(report, args.json)
            base = dict(robots=args.robots, steps=args.steps, deadline_s=args.deadline, progress=True,
                        server_pid=srv.pid)
            capacity = None
            if "throughput" not in skip:
                # the CPU is shared and its speed drifts by tens of percent from minute to minute:
                # time the engine right before and right after each run and compare with their mean
                report["throughput"] = {}
                before = eng_tp
                for name, where in (("zenoh", {"zenoh": endpoint}), ("http", {"url": srv.url})):
                    print(f"throughput: {args.robots} robots closed loop over {name}, {args.throughput_s:g} s",
                          flush=True)
                    r = run_loadtest(LoadConfig(**where, **base, duration_s=args.throughput_s, rate=0,
                                                robot_prefix=f"tp{name}"))
                    r.pop("timeline")
                    after = engine_throughput(engine, geometry, args)
                    ref = (before["samples_per_s"] + after["samples_per_s"]) / 2
                    r["engine_before_after_samples_per_s"] = [before["samples_per_s"], after["samples_per_s"]]
                    r["ratio_to_engine"] = r["samples_per_s"] / ref
                    if r["steady_samples_per_s"]:
                        r["steady_ratio_to_engine"] = r["steady_samples_per_s"] / ref
                        if "engine_best" in report:  # timed at the start, unlike ref: a rough second view
                            r["steady_ratio_to_engine_best"] = (r["steady_samples_per_s"]
                                                                / report["engine_best"]["samples_per_s"])
                    # the same engine inside the server, timed during this very run (same CPU contention)
                    inside = r["compute_s_by_batch_size"].get(str(args.batch))
                    if inside:
                        r["engine_in_server_samples_per_s"] = inside["samples_per_s"]
                        r["steady_ratio_to_engine_in_server"] = (r["steady_samples_per_s"] or r["samples_per_s"]) / \
                            inside["samples_per_s"]
                    report["throughput"][name] = r
                    save(report, args.json)
                    print(f"  steady {r['steady_samples_per_s'] or 0:.3f} samples/s = "
                          f"{r.get('steady_ratio_to_engine', 0) * 100:.1f} % of the engine timed before/after "
                          f"({before['samples_per_s']:.3f}, {after['samples_per_s']:.3f}), "
                          f"{r.get('steady_ratio_to_engine_in_server', 0) * 100:.1f} % of the engine inside the "
                          f"server; batches {r['batch_sizes']}, shed {r['shed']} (waited out {r['backoffs']}), lost {r['lost']}, "
                          f"mismatched {r['mismatched']}",
                          flush=True)
                    before = after
                zt = report["throughput"]["zenoh"]
                capacity = zt["steady_samples_per_s"] or zt["samples_per_s"]
            del engine  # from here on only the server computes
            if "overload" not in skip:
                capacity = capacity or eng_tp["samples_per_s"]
                report["overload"] = {"capacity_samples_per_s": capacity}
                for label, factor in (("unloaded", args.unloaded_fraction), ("overload", args.overload)):
                    rate = factor * capacity / args.robots
                    print(f"{label}: {factor:g} x capacity = {rate * args.robots:.3f} req/s over Zenoh, "
                          f"{args.load_s:g} s", flush=True)
                    r = run_loadtest(LoadConfig(zenoh=endpoint, **base, duration_s=args.load_s, rate=rate,
                                                in_flight=64, robot_prefix=f"ol{label}"))
                    r["offered_rps"] = rate * args.robots
                    report["overload"][label] = r
                    plot_report(r, args.json.with_name(f"{args.json.stem}-{label}.png"))
                    save(report, args.json)
                    lat = r["latency_s"]
                    print(f"  ok {r['ok']}, shed {r['shed']}, lost {r['lost']}, mismatched {r['mismatched']}, "
                          f"p50 {lat['p50']}, p99 {lat['p99']}, server RSS {r['rss_mb']['server'] and {k: round(v, 1) for k, v in r['rss_mb']['server'].items() if k != 'samples'}}",  # noqa: E501
                          flush=True)
                u, o = report["overload"]["unloaded"], report["overload"]["overload"]
                if u["latency_s"]["p99"] and o["latency_s"]["p99"]:
                    report["overload"]["p99_ratio"] = o["latency_s"]["p99"] / u["latency_s"]["p99"]
                    print(f"  accepted p99 ratio overload/unloaded: {report['overload']['p99_ratio']:.2f}", flush=True)
        finally:
            srv.terminate(120)
            report["server_log_tail"] = srv.log()[-2000:]
    save(report, args.json)
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(module_main(add_arguments, run, __doc__, raw_description=True))
