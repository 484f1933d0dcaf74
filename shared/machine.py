"""The one description of the machine a measurement ran on, for every benchmark and report record."""

from __future__ import annotations

import os
import platform
from collections.abc import Iterable
from typing import Any

__all__ = ["cpu_model", "describe_machine", "vector_extensions"]


def cpu_model() -> str:
    """The CPU's model name where the OS tells it (``/proc/cpuinfo``), else the architecture."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def vector_extensions() -> dict[str, bool]:
    """Whether the CPU has AVX2 and AVX-512F (``/proc/cpuinfo`` flags; empty where the OS does not say)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                    return {"avx2": "avx2" in flags, "avx512f": "avx512f" in flags}
    except OSError:
        pass
    return {}


def _version(package: str) -> str | None:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(package)
    except PackageNotFoundError:
        return None


def describe_machine(libraries: Iterable[str] = ()) -> dict[str, Any]:
    """Platform, Python, CPU (``processor``: the architecture; ``cpu``: its model name; ``avx2`` /
    ``avx512f``: its vector extensions where the OS says), visible cores, the
    1-minute load average and the installed versions of numpy and of ``libraries`` (None when one is not
    installed; nothing is imported)."""
    try:
        load: float | None = round(os.getloadavg()[0], 2)
    except OSError:
        load = None
    info: dict[str, Any] = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "processor": platform.processor() or platform.machine(),
        "cpu": cpu_model(),
        **vector_extensions(),
        "cpu_count": os.cpu_count(),
        "load_avg_1min": load,
    }
    for lib in ("numpy", *libraries):
        info[lib] = _version(lib)
    return info
