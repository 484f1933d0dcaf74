"""The robot's occupancy map (OctoMap semantics, chunked storage, numba ray traversal).

Importing this package is light (numpy only); the numba kernels compile, or load from the cache, on
first use.
"""

from occdiff.client.mapping.map import MAP_FORMAT, OccupancyMap, ScanStats, View
from occdiff.client.mapping.sensor_model import PredictionModel, SensorModel

__all__ = ["MAP_FORMAT", "OccupancyMap", "PredictionModel", "ScanStats", "SensorModel", "View"]
