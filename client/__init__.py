"""occdiff.client: the robot-side half: occupancy map, merging, frontiers, transports and the online
loop. Light: imports shared, numpy, scipy (never torch, never the server).

The main API is importable from here, as from httpx's top level::

    from occdiff.client import ClientConfig, OccupancyMap, PredictionClient, RobotLoop, TransportError

Each name is imported on first use (PEP 562 ``__getattr__``), so ``import occdiff.client`` itself loads
nothing beyond the standard library: ``OccupancyMap`` brings numpy and msgpack, ``PredictionClient``
httpx, and Zenoh only comes with a Zenoh predictor. The errors are those of :mod:`occdiff.shared.errors`
(one tree for the whole project).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from occdiff.client.frontiers import FrontierConfig, select_frontiers
    from occdiff.client.mapping import OccupancyMap, PredictionModel, SensorModel
    from occdiff.client.mapping.merge import merge_osmm, merge_pmm
    from occdiff.client.robot import RobotConfig, RobotLoop
    from occdiff.client.transports import ClientConfig, ModelInfo, PredictionClient, PredictionResult
    from occdiff.shared.errors import (
        BodyTimeout,
        ConfigError,
        ConflictingVoxels,
        DataError,
        DeadlineExceeded,
        FieldError,
        FieldTypeError,
        FieldValueError,
        GeometryError,
        MalformedMessage,
        MessageTooLarge,
        MissingField,
        ModelError,
        NoServerAvailable,
        OccdiffError,
        Overloaded,
        ProtocolError,
        ServerInternal,
        ServiceError,
        ShapeMismatch,
        ShuttingDown,
        TransportError,
        Unauthorized,
        UnknownField,
        VersionMismatch,
    )

_ERRORS = (
    "BodyTimeout", "ConfigError", "ConflictingVoxels", "DataError", "DeadlineExceeded", "FieldError",
    "FieldTypeError", "FieldValueError", "GeometryError", "MalformedMessage", "MessageTooLarge", "MissingField",
    "ModelError", "NoServerAvailable", "OccdiffError", "Overloaded", "ProtocolError", "ServerInternal",
    "ServiceError", "ShapeMismatch", "ShuttingDown", "TransportError", "Unauthorized", "UnknownField",
    "VersionMismatch",
)

#: public name -> the module that defines it
_HOMES: dict[str, str] = {
    "ClientConfig": "occdiff.client.transports",
    "FrontierConfig": "occdiff.client.frontiers",
    "ModelInfo": "occdiff.client.transports",
    "OccupancyMap": "occdiff.client.mapping",
    "PredictionClient": "occdiff.client.transports",
    "PredictionModel": "occdiff.client.mapping",
    "PredictionResult": "occdiff.client.transports",
    "RobotConfig": "occdiff.client.robot",
    "RobotLoop": "occdiff.client.robot",
    "SensorModel": "occdiff.client.mapping",
    "merge_osmm": "occdiff.client.mapping.merge",
    "merge_pmm": "occdiff.client.mapping.merge",
    "select_frontiers": "occdiff.client.frontiers",
    **{name: "occdiff.shared.errors" for name in _ERRORS},
}

__all__ = [
    "BodyTimeout", "ClientConfig", "ConfigError", "ConflictingVoxels", "DataError", "DeadlineExceeded",
    "FieldError", "FieldTypeError", "FieldValueError", "FrontierConfig", "GeometryError", "MalformedMessage",
    "MessageTooLarge", "MissingField", "ModelError", "ModelInfo", "NoServerAvailable", "OccdiffError",
    "OccupancyMap", "Overloaded", "PredictionClient", "PredictionModel", "PredictionResult", "ProtocolError",
    "RobotConfig", "RobotLoop", "SensorModel", "ServerInternal", "ServiceError", "ShapeMismatch",
    "ShuttingDown", "TransportError", "Unauthorized", "UnknownField", "VersionMismatch", "merge_osmm",
    "merge_pmm", "select_frontiers",
]


def __getattr__(name: str) -> Any:
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(home), name)
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
