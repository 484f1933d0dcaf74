"""Zenoh authentication and access control against none: ``occdiff loadtest`` throughput, side by side.

Two loopback fleets run at once, each a real ``occdiff router`` and a real ``occdiff serve`` (client mode)
with the same model and settings: one open (``tcp/``, no access control), one made by
``occdiff security init`` (mutual TLS, the generated access control, optionally user/password too).
Closed-loop load (``--robots`` robots, one request each in flight) goes to one fleet at a time,
alternating open / secure for ``--rounds`` rounds of ``--seconds`` each, so drift on a shared machine hits
both alike. Target: secure throughput >= 95 % of open throughput.

    python -m occdiff.bench.security --json bench/results/security-cpu.json
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from occdiff.bench import module_main, write_json
from occdiff.shared.errors import ConfigError


def _router(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    with log.open("wb") as out:
        proc = subprocess.Popen([sys.executable, "-m", "occdiff", "router", *args], stdout=out, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 30
    while "listening on" not in log.read_text(errors="replace"):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"router did not start:\n{log.read_text(errors='replace')}")
        time.sleep(0.05)
    return proc


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, help="model directory (default: a tiny random U-Net, so the "
                                                   "transport's share of the time is as large as it gets)")
    parser.add_argument("--robots", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=8.0, help="length of one load round")
    parser.add_argument("--rounds", type=int, default=3, help="rounds per fleet, alternating")
    parser.add_argument("--steps", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each server")
    parser.add_argument("--auth", choices=("mtls", "both"), default="mtls")
    parser.add_argument("--json", type=Path, help="write the results here")


def run(args: argparse.Namespace) -> int:
    if not (1 <= args.rounds <= 10 and 0 < args.seconds <= 30):
        raise ConfigError("keep it short: --rounds 1-10, --seconds up to 30")

    from occdiff.client.loadtest import LoadConfig, run_loadtest
    from occdiff.model.devices import describe_machine
    from occdiff.security import FleetSpec, Identity, write_fleet
    from occdiff.testing import free_port, save_untrained_model, start_test_server

    work = Path(tempfile.mkdtemp(prefix="occdiff-bench-security-"))
    model = args.model
    if model is None:
        model = save_untrained_model(work / "tiny", model_id="tiny-bench")
    robots = tuple(Identity(f"r{i}-0", "robot") for i in range(args.robots))  # loadtest's robot ids
    spec = FleetSpec(robots=robots, servers=(Identity("server", "server", "*"),), auth=args.auth)
    write_fleet(spec, work / "fleet")
    open_ep, secure_ep = f"tcp/127.0.0.1:{free_port()}", f"tls/localhost:{free_port()}"
    procs: list[Any] = []
    try:
        procs.append(_router(["--listen", open_ep], work / "router-open.log"))
        procs.append(_router(["--listen", secure_ep, "--config", str(work / "fleet" / "router.json5")],
                             work / "router-secure.log"))
        common = ["--max-batch-samples", str(args.robots), "--max-queue-samples", str(4 * args.robots)]
        servers = {
            "open": start_test_server(model, zenoh_endpoint=open_ep, zenoh_mode="client", server_id="open",
                                      threads=args.threads, extra_args=common, log_dir=work / "serve-open"),
            "secure": start_test_server(model, zenoh_endpoint=secure_ep, zenoh_mode="client", server_id="secure",
                                        threads=args.threads, log_dir=work / "serve-secure",
                                        extra_args=[*common, "--zenoh-config", str(work / "fleet" / "server.json5")]),
        }
        procs += servers.values()
        runs: dict[str, list[dict[str, Any]]] = {"open": [], "secure": []}
        for _ in range(args.rounds):
            for name in ("open", "secure"):
                report = _load(name, open_ep if name == "open" else secure_ep, work, args, LoadConfig, run_loadtest)
                runs[name].append(report)
                print(f"{name:6s} {report['throughput_rps']:7.2f} req/s  ok {report['ok']}  "
                      f"p50 {report['latency_s']['p50'] * 1e3:.1f} ms", flush=True)
    finally:
        for p in procs:
            p.kill()
            if isinstance(p, subprocess.Popen):
                p.wait(timeout=20)
    rps = {k: [r["throughput_rps"] for r in v] for k, v in runs.items()}
    ratio = sum(rps["secure"]) / sum(rps["open"])
    result = {
        "benchmark": "security", "auth": args.auth, "robots": args.robots, "seconds_per_round": args.seconds,
        "rounds": args.rounds, "steps": args.steps, "threads": args.threads,
        "model": "tiny (random weights)" if args.model is None else str(args.model),
        "throughput_rps": rps, "median_rps": {k: statistics.median(v) for k, v in rps.items()},
        "secure_over_open": ratio, "target": 0.95, "met": ratio >= 0.95,
        "latency_p50_s": {k: [r["latency_s"]["p50"] for r in v] for k, v in runs.items()},
        "lost_or_mismatched": {k: sum(r["lost"] + r["mismatched"] for r in v) for k, v in runs.items()},
        "machine": describe_machine(),
    }
    print(f"secure / open throughput: {ratio:.3f} (target >= 0.95)")
    if args.json:
        write_json(args.json, result, indent=2, end="\n")
    return 0


def _load(name: str, endpoint: str, work: Path, args: argparse.Namespace, LoadConfig: Any,
          run_loadtest: Any) -> dict[str, Any]:
    """One round of closed-loop load on one fleet: one ``occdiff loadtest`` run of one robot per robot, in
    parallel threads, merged. The same on both fleets; on the secure one each robot has its own credential
    (the access control pins an identity to one robot id, so one loadtest run cannot speak for several)."""
    from concurrent.futures import ThreadPoolExecutor

    def one(i: int) -> dict[str, Any]:
        config = str(work / "fleet" / f"r{i}-0.json5") if name == "secure" else None
        return dict(run_loadtest(LoadConfig(zenoh=endpoint, robots=1, duration_s=args.seconds, rate=0,
                                            steps=args.steps, progress=False, robot_prefix=f"r{i}-",
                                            zenoh_config=config, seed=i)))

    with ThreadPoolExecutor(args.robots) as pool:
        parts = list(pool.map(one, range(args.robots)))
    lat = sorted(p["latency_s"]["p50"] for p in parts if p["latency_s"]["p50"] is not None)
    return {"throughput_rps": sum(p["throughput_rps"] for p in parts), "ok": sum(p["ok"] for p in parts),
            "lost": sum(p["lost"] for p in parts), "mismatched": sum(p["mismatched"] for p in parts),
            "latency_s": {"p50": statistics.median(lat) if lat else None}}


if __name__ == "__main__":
    raise SystemExit(module_main(add_arguments, run, __doc__.split("\n\n")[0]))
