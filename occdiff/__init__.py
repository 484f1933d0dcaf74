"""occdiff: online diffusion-based 3D occupancy prediction for exploring robots.

Subpackages: :mod:`occdiff.shared` (cube contract, wire protocol), :mod:`occdiff.server`
(diffusion engine and prediction service), :mod:`occdiff.client` (robot-side map, merging,
frontiers, transports), :mod:`occdiff.sim` (worlds, LiDAR, datasets), :mod:`occdiff.eval`
(the paper's experiments).
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("occdiff")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
