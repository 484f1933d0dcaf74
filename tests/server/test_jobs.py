"""run_isolated: a batch the engine raises on runs again job by job."""

from __future__ import annotations

import pytest
from server_fakes import FakeEngine, make_job

from occdiff.server.jobs import run_isolated


class OutOfMemoryOnBatches(FakeEngine):
    """Fails any batch of more than one job (a device that cannot hold a batch); single jobs run."""

    def run(self, jobs):
        out = super().run(jobs)
        if len(jobs) > 1:
            raise MemoryError("batch too big")
        return out


def test_a_healthy_batch_runs_once():
    engine = FakeEngine()
    run = run_isolated(engine, [make_job(1), make_job(2)])
    assert not run.split and len(run.outputs) == 2 and len(engine.batches) == 1


def test_a_batch_that_fails_as_a_whole_is_answered_job_by_job():
    engine = OutOfMemoryOnBatches()
    run = run_isolated(engine, [make_job(1), make_job(2, n_samples=2)])
    assert run.split
    assert [o.shape[0] for o in run.outputs] == [1, 2]
    assert [len(b) for b in engine.batches] == [2, 1, 1]


def test_a_single_job_raises_as_it_is():
    engine = FakeEngine(fail_with=ValueError("bad masks"))
    with pytest.raises(ValueError, match="bad masks"):
        run_isolated(engine, [make_job(1)])
    engine = FakeEngine(fail_with=ValueError("bad masks"))
    run = run_isolated(engine, [make_job(1), make_job(2)])
    assert run.split and all(isinstance(o, ValueError) for o in run.outputs)


def test_probability_is_asked_for_only_when_a_job_wants_it():
    from server_fakes import ProbabilityFakeEngine

    engine = ProbabilityFakeEngine()
    run = run_isolated(engine, [make_job(1), make_job(2)])
    assert engine.probability_batches == [] and run.probability == [None, None]
    run = run_isolated(engine, [make_job(1), make_job(2, n_samples=2, probability=True)])
    assert len(engine.probability_batches) == 1 and run.probability[0] is None
    assert run.probability[1].shape == run.outputs[1].shape[1:]


def test_a_split_batch_keeps_each_jobs_probability():
    from server_fakes import ProbabilityFakeEngine

    class Split(OutOfMemoryOnBatches, ProbabilityFakeEngine):
        pass

    run = run_isolated(Split(), [make_job(1, probability=True), make_job(2)])
    assert run.split and run.probability[0] is not None and run.probability[1] is None
