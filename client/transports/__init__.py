"""How a robot reaches prediction servers: a Zenoh predictor and an HTTP predictor behind one
:class:`~occdiff.client.transports.base.Predictor` interface, and the
:class:`~occdiff.client.transports.client.PredictionClient` that routes over them (Zenoh first,
HTTP as the fallback, bounded retries, never blocking the caller).

Zenoh is imported only when a Zenoh predictor is built (``occdiff.client.transports.zenoh``).
"""

from occdiff.client.transports.base import ModelInfo, Predictor, is_retryable
from occdiff.client.transports.client import ClientConfig, PredictionClient, PredictionResult, choose_server
from occdiff.client.transports.http import HttpPredictor

__all__ = [
    "ClientConfig",
    "HttpPredictor",
    "ModelInfo",
    "PredictionClient",
    "PredictionResult",
    "Predictor",
    "choose_server",
    "is_retryable",
]
