from prometheus_client import CollectorRegistry

from occdiff.server.batcher import BatchReport
from occdiff.server.metrics import ServerMetrics


def _report(compute_s: float, samples: int = 8) -> BatchReport:
    return BatchReport(requests=2, samples=samples, compute_s=compute_s, queued_s=(0.1, 0.2), sampler="ddpm",
                       steps=30, failed=False)


def test_a_batch_longer_than_the_rate_window_is_counted_not_fatal():
    registry = CollectorRegistry()
    metrics = ServerMetrics(registry)
    metrics.on_batch(_report(45.0))  # used to empty the window and raise IndexError in the batcher thread
    metrics.on_batch(_report(45.0))
    rate = registry.get_sample_value("occdiff_samples_per_second")
    assert rate is not None and 0.0 < rate <= 16 / 45.0 + 1e-6
