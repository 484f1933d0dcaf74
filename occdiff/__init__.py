"""occdiff: online diffusion-based 3D occupancy prediction for exploring robots.

Subpackages: :mod:`occdiff.shared` (cube contract, wire protocol), :mod:`occdiff.server`
(diffusion engine and prediction service), :mod:`occdiff.client` (robot-side map, merging,
frontiers, transports), :mod:`occdiff.sim` (worlds, LiDAR, datasets), :mod:`occdiff.eval`
(the paper's experiments).
"""

from __future__ import annotations

__all__ = ["__version__"]


def __getattr__(name: str) -> str:
    # read on first use: importlib.metadata is slow to import, and ``import occdiff.client`` on a robot
    # should not pay for it
    if name != "__version__":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        value = version("occdiff")
    except PackageNotFoundError:  # running from a source tree that is not installed
        value = "0.0.0+unknown"
    globals()["__version__"] = value
    return value
