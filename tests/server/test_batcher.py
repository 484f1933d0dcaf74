"""The batcher's pure core with a fake engine: ordering, batching, grouping, deadlines, fairness, shedding, drain."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future

import numpy as np
import pytest
from server_fakes import FakeEngine, make_job

from occdiff.server.batcher import BatchCostModel, Batcher, BatchObserver, BatchPolicy, BatchReport
from occdiff.shared.errors import DeadlineExceeded, Overloaded, ServerInternal, ShuttingDown


def markers(batch) -> list[int]:
    """Decode the marker of each job in a recorded batch (see make_job)."""
    out = []
    for job in batch:
        bits = job.occupied.reshape(-1)[:40]
        out.append(int(sum(int(b) << i for i, b in enumerate(bits))))
    return out


@pytest.fixture
def engine():
    return FakeEngine()


def make(engine, **policy) -> Batcher:
    return Batcher(engine, BatchPolicy(**policy)).start()


def wait_started(engine: FakeEngine) -> None:
    assert engine.started.wait(5), "the engine never started a batch"


def hold_on(b: Batcher, engine: FakeEngine, robot: str = "r1", marker: int = 0) -> Future:
    """Hold ``engine`` on a running batch of one request, ``robot``'s job ``marker``: what is submitted
    next queues behind it. Returns the running request's future."""
    engine.hold()
    first = b.submit(robot, make_job(marker))
    wait_started(engine)
    return first


@contextlib.contextmanager
def serving(b: Batcher, engine: FakeEngine) -> Iterator[Batcher]:
    """``b`` for the ``with`` block; then ``engine`` released (a failing test may leave it held) and ``b`` closed."""
    try:
        yield b
    finally:
        engine.release()
        b.close()


def test_results_match_their_requests_in_fifo_order(engine):
    b = make(engine, max_batch_samples=4, max_wait_s=0.0, max_queue_samples=64)
    with serving(b, engine):
        first = hold_on(b, engine, "r1", 1)
        futs = [b.submit("r1", make_job(m, n_samples=2)) for m in range(2, 8)]
        engine.release()
        for m, f in zip(range(2, 8), futs, strict=True):
            res = f.result(5)
            assert res.occupied.shape == (2, 3, 4, 4)
            expect = make_job(m).occupied
            # every sample keeps the job's observed voxels: the result belongs to this request
            assert np.array_equal(res.occupied[0] & ~expect, np.eye(1, 48, 0, dtype=bool).reshape(3, 4, 4) & ~expect)
            assert (res.occupied & expect).sum() == 2 * expect.sum()
        assert first.result(5).batch_samples == 1
        seen = [m for batch in engine.batches for m in markers(batch)]
        assert seen == list(range(1, 8))


def test_batches_fill_up_to_max_samples(engine):
    b = make(engine, max_batch_samples=4, max_wait_s=0.0, max_queue_samples=64)
    with serving(b, engine):
        hold_on(b, engine)
        futs = [b.submit("r1", make_job(m)) for m in range(1, 7)]
        engine.release()
        res = [f.result(5) for f in futs]
        assert [len(x) for x in engine.batches] == [1, 4, 2]
        assert [r.batch_samples for r in res] == [4, 4, 4, 4, 2, 2]
        assert all(r.batch_requests == r.batch_samples for r in res)


def test_a_lone_request_waits_at_most_max_wait(engine):
    b = make(engine, max_batch_samples=8, max_wait_s=0.15, max_queue_samples=64, early_start=False)
    with serving(b, engine):
        t0 = time.monotonic()
        b.submit("r1", make_job(1)).result(5)
        took = time.monotonic() - t0
        assert 0.13 <= took < 1.0, took


@pytest.mark.slow
def test_early_start_skips_the_wait_when_every_active_robot_is_queued(engine):
    b = make(engine, max_batch_samples=8, max_wait_s=0.4, max_queue_samples=64)
    with serving(b, engine):
        t0 = time.monotonic()
        for m in (1, 2):
            b.submit("solo", make_job(m)).result(5)
        assert time.monotonic() - t0 < 0.3  # the only robot around: no reason to wait
        for m in (3, 4):
            b.submit("once-" + str(m), make_job(m)).result(5)  # one-off ids never make others wait
        t0 = time.monotonic()
        b.submit("solo", make_job(5)).result(5)
        assert time.monotonic() - t0 < 0.3
        for m in (6, 7):  # a second robot comes back: it is active now (waits for "solo" meanwhile)
            b.submit("other", make_job(m)).result(5)
        first = b.submit("solo", make_job(8))
        time.sleep(0.2)
        assert not first.done()  # waits for "other", who is expected back
        t1 = time.monotonic()
        second = b.submit("other", make_job(9))
        assert first.result(5).batch_requests == 2 and second.result(5).batch_requests == 2
        assert time.monotonic() - t1 < 0.3


@pytest.mark.slow
def test_closed_loop_robots_that_split_into_cohorts_merge_again():
    engine = FakeEngine(compute_s=0.15)
    b = Batcher(engine, BatchPolicy(max_batch_samples=4, max_wait_s=0.0, max_queue_samples=16,
                                    wait_fraction=0.3)).start()

    def robot(name: str, delay: float) -> None:
        time.sleep(delay)
        for i in range(6):
            b.submit(name, make_job(i)).result(10)

    try:
        a = threading.Thread(target=robot, args=("a", 0.0))
        c = threading.Thread(target=robot, args=("c", 0.05))  # arrives while a runs alone: two cohorts
        a.start()
        c.start()
        a.join(20)
        c.join(20)
        sizes = [len(x) for x in engine.batches]
        # a starts alone and c follows alone (neither is a repeat customer yet); once both are, the one
        # queued waits for the other's next request instead of running alone, so they share the batches
        # after (without that: twelve batches of one)
        assert sizes[:2] == [1, 1] and sizes[-4:-1] == [2, 2, 2] and len(sizes) <= 9, sizes
    finally:
        b.close()


def test_a_full_batch_does_not_wait(engine):
    b = make(engine, max_batch_samples=4, max_wait_s=5.0, max_queue_samples=64, early_start=False)
    with serving(b, engine):
        t0 = time.monotonic()
        futs = [b.submit(f"r{i}", make_job(i)) for i in range(4)]
        for f in futs:
            f.result(3)
        assert time.monotonic() - t0 < 2.0
        assert [len(x) for x in engine.batches] == [4]


def test_batches_group_by_sampler_and_steps(engine):
    b = make(engine, max_batch_samples=8, max_wait_s=0.0, max_queue_samples=64)
    with serving(b, engine):
        hold_on(b, engine, "r0")
        kinds = [("ddpm", 30), ("ddim", 30), ("ddpm", 10), ("ddpm", 30), ("ddim", 30), ("ddpm", 10)]
        futs = [b.submit(f"r{i}", make_job(i, sampler=s, steps=n)) for i, (s, n) in enumerate(kinds, 1)]
        engine.release()
        for f, (s, n) in zip(futs, kinds, strict=True):
            r = f.result(5)
            assert (r.sampler, r.steps) == (s, n)
        groups = [{(j.sampler, j.steps) for j in batch} for batch in engine.batches[1:]]
        assert all(len(g) == 1 for g in groups)
        assert [len(x) for x in engine.batches[1:]] == [2, 2, 2]


def test_expired_requests_are_answered_and_never_computed(engine):
    b = make(engine, max_batch_samples=8, max_wait_s=0.0, max_queue_samples=64)
    with serving(b, engine):
        hold_on(b, engine, "r0")
        late = b.submit("r1", make_job(41), deadline_s=0.05)
        ok = b.submit("r2", make_job(42), deadline_s=30.0)
        with pytest.raises(DeadlineExceeded, match="deadline of 0.05 s passed"):
            late.result(5)  # answered while the engine is still busy, not after it
        engine.release()
        assert ok.result(5).occupied.shape[0] == 1
        assert 41 not in [m for batch in engine.batches for m in markers(batch)]


def test_a_spent_budget_is_refused_at_submit(engine):
    b = make(engine)
    try:
        with pytest.raises(DeadlineExceeded):
            b.submit("r1", make_job(1), received_s=time.monotonic() - 2.0, deadline_s=1.0)
        assert engine.batches == []
    finally:
        b.close()


def test_a_flooding_robot_does_not_starve_another(engine):
    b = make(engine, max_batch_samples=2, max_wait_s=0.0, max_queue_samples=64)
    with serving(b, engine):
        hold_on(b, engine, "flood")
        flood = [b.submit("flood", make_job(m)) for m in range(1, 11)]
        other = b.submit("calm", make_job(99))
        engine.release()
        other.result(5)
        for f in flood:
            f.result(5)
        # the calm robot's request rides in the first batch after the running one, not after ten floods
        assert 99 in markers(engine.batches[1])


def test_round_robin_alternates_between_robots(engine):
    b = make(engine, max_batch_samples=1, max_wait_s=0.0, max_queue_samples=64)
    with serving(b, engine):
        hold_on(b, engine, "a")
        for m in range(1, 4):
            b.submit("a", make_job(m))
        futs = [b.submit("b", make_job(10 + m)) for m in range(1, 4)]
        engine.release()
        for f in futs:
            f.result(5)
        order = [markers(x)[0] for x in engine.batches[1:]]
        assert order[:6] == [1, 11, 2, 12, 3, 13] or order[:6] == [11, 1, 12, 2, 13, 3]


def test_a_full_queue_sheds_at_once_with_retry_after(engine):
    b = make(engine, max_batch_samples=2, max_wait_s=0.0, max_queue_samples=3)
    with serving(b, engine):
        hold_on(b, engine)
        kept = [b.submit("r1", make_job(m)) for m in (1, 2, 3)]
        t0 = time.monotonic()
        with pytest.raises(Overloaded, match="queue is full") as info:
            b.submit("r1", make_job(4))
        assert time.monotonic() - t0 < 0.1
        assert info.value.retry_after_s > 0
        assert b.queue_depth == (3, 3)
        engine.release()
        for f in kept:
            f.result(5)


def test_one_request_always_fits_an_empty_queue(engine):
    b = make(engine, max_batch_samples=2, max_wait_s=0.0, max_queue_samples=1)
    with serving(b, engine):
        assert b.submit("r1", make_job(1, n_samples=4)).result(5).occupied.shape[0] == 4


def test_a_full_queue_evicts_the_biggest_holder_for_a_small_one(engine):
    b = make(engine, max_batch_samples=2, max_wait_s=0.0, max_queue_samples=3)
    with serving(b, engine):
        hold_on(b, engine, "flood")
        floods = [b.submit("flood", make_job(m)) for m in (1, 2, 3)]
        calm = b.submit("calm", make_job(9))
        with pytest.raises(Overloaded, match="evicted"):
            floods[-1].result(1)
        # now calm would hold 2, flood holds 2: calm is not more deserving, so it is shed, flood kept
        with pytest.raises(Overloaded, match="queue is full"):
            b.submit("calm", make_job(10))
        assert not floods[1].done()
        engine.release()
        calm.result(5)
        floods[0].result(5)


def test_drain_finishes_queued_work_and_refuses_new(engine):
    b = make(engine, max_batch_samples=2, max_wait_s=0.0, max_queue_samples=64)
    running = hold_on(b, engine)
    queued = [b.submit("r1", make_job(m)) for m in range(1, 5)]
    closer = threading.Thread(target=b.close, kwargs={"timeout_s": 10})
    closer.start()
    deadline = time.monotonic() + 2
    while not b.closing and time.monotonic() < deadline:
        time.sleep(0.005)
    with pytest.raises(ShuttingDown):
        b.submit("r2", make_job(9))
    engine.release()
    closer.join(10)
    assert not closer.is_alive()
    assert running.result(1).occupied.shape[0] == 1
    assert all(f.result(1).occupied.shape[0] == 1 for f in queued)


def test_close_without_drain_answers_the_queue_shutting_down(engine):
    b = make(engine, max_batch_samples=1, max_wait_s=0.0, max_queue_samples=64)
    running = hold_on(b, engine)
    queued = b.submit("r1", make_job(1))
    threading.Timer(0.1, engine.release).start()
    assert b.close(drain=False, timeout_s=5)
    with pytest.raises(ShuttingDown):
        queued.result(1)
    assert running.result(1) is not None


def test_a_drain_that_times_out_answers_what_is_left(engine):
    b = make(engine, max_batch_samples=1, max_wait_s=0.0, max_queue_samples=64)
    hold_on(b, engine)
    queued = b.submit("r1", make_job(1))
    stopped = b.close(timeout_s=0.1)
    with pytest.raises(ShuttingDown):
        queued.result(1)
    assert not stopped  # the running batch is still held
    engine.release()


def test_an_engine_failure_fails_its_batch_not_the_worker():
    engine = FakeEngine(fail_with=RuntimeError("boom"))
    b = make(engine, max_wait_s=0.0)
    with serving(b, engine):
        with pytest.raises(ServerInternal, match="boom"):
            b.submit("r1", make_job(1)).result(5)
        engine.fail_with = None
        assert b.submit("r1", make_job(2)).result(5).occupied.shape[0] == 1


class PoisonEngine(FakeEngine):
    """Raises on any batch that holds the job with marker ``poison``."""

    def __init__(self, poison: int) -> None:
        super().__init__()
        self.poison = poison

    def run(self, jobs):
        out = super().run(jobs)
        if self.poison in markers(jobs):
            raise FloatingPointError(f"non-finite sample in job {self.poison}")
        return out


def test_one_bad_job_fails_alone_and_its_batch_companions_get_answers():
    engine = PoisonEngine(poison=2)
    b = make(engine, max_batch_samples=4, max_wait_s=0.0, max_queue_samples=64)
    with serving(b, engine):
        hold_on(b, engine, "r0")
        futs = {m: b.submit(f"r{m}", make_job(m)) for m in (1, 2, 3)}
        engine.release()
        with pytest.raises(ServerInternal, match="failed on this request: FloatingPointError: non-finite sample in job 2"):
            futs[2].result(5)
        for m in (1, 3):
            res = futs[m].result(5)
            assert (res.occupied & make_job(m).occupied).sum() == make_job(m).occupied.sum()  # its own answer
            assert res.batch_requests == 3
        # the batch of three failed as a whole, then each job ran alone
        assert [markers(x) for x in engine.batches[1:]] == [[1, 2, 3], [1], [2], [3]]
        assert b.submit("r1", make_job(4)).result(5).occupied.shape[0] == 1  # the worker lives on


def test_a_cancelled_request_is_never_computed(engine):
    b = make(engine, max_batch_samples=4, max_wait_s=0.0, max_queue_samples=64)
    with serving(b, engine):
        hold_on(b, engine)
        gone = b.submit("r2", make_job(77))
        assert gone.cancel()
        kept = b.submit("r3", make_job(78))
        engine.release()
        kept.result(5)
        assert 77 not in [m for batch in engine.batches for m in markers(batch)]


def test_the_observer_hears_batches_and_queue_depth(engine):
    class Rec(BatchObserver):
        def __init__(self):
            self.reports: list[BatchReport] = []
            self.depths: list[tuple[int, int]] = []

        def on_batch(self, report):
            self.reports.append(report)

        def on_queue(self, requests, samples):
            self.depths.append((requests, samples))

    rec = Rec()
    b = Batcher(engine, BatchPolicy(max_batch_samples=4, max_wait_s=0.0), observer=rec).start()
    try:
        b.submit("r1", make_job(1, n_samples=3)).result(5)
    finally:
        b.close()
    assert rec.reports[0].samples == 3 and rec.reports[0].requests == 1 and not rec.reports[0].failed
    assert (1, 3) in rec.depths and rec.depths[-1] == (0, 0)


@pytest.mark.parametrize("kw", [{"max_batch_samples": 0}, {"max_wait_s": -1}, {"max_queue_samples": 0},
                                {"latency_budget_s": 0}, {"latency_budget_s": float("nan")}])
def test_policy_validates(kw):
    with pytest.raises(ValueError):
        BatchPolicy(**kw)


def test_cost_model_interpolates_and_bounds_its_estimates():
    cost = BatchCostModel(smoothing=0.5)
    assert not cost.ready and cost.estimate(1, 30) is None and cost.batches_s(3, 30, 8) is None
    cost.observe(2, 10, 2.0)  # 0.2 s per step at 2 samples
    assert cost.estimate(2, 30) == pytest.approx(6.0)
    assert cost.estimate(1, 10) == pytest.approx(2.0)  # below the smallest size seen: held
    assert cost.estimate(4, 10) == pytest.approx(4.0)  # above the largest: in proportion (an upper bound)
    cost.observe(8, 10, 5.0)
    assert cost.estimate(5, 10) == pytest.approx(2.0 + 0.5 * 3.0)  # linear between 2 and 8
    cost.observe(8, 10, 7.0)  # smoothed: 0.5 * 5 + 0.5 * 7
    assert cost.estimate(8, 10) == pytest.approx(6.0)
    assert cost.batches_s(19, 10, 8) == pytest.approx(2 * 6.0 + cost.estimate(3, 10))
    cost.observe(0, 10, 1.0)  # nonsense is ignored
    cost.observe(3, 10, float("nan"))
    assert cost.estimate(3, 10) == pytest.approx(2.0 + (6.0 - 2.0) / 6)


class ManualClock:
    def __init__(self) -> None:
        self.now = 1000.0
        self._lock = threading.Lock()
        self._batchers: list[Batcher] = []

    def __call__(self) -> float:
        with self._lock:
            return self.now

    def advance(self, s: float) -> None:
        with self._lock:
            self.now += s
        for b in self._batchers:  # a worker waiting on this clock re-reads it now, not after a real wait
            with b._cond:
                b._cond.notify_all()


def clocked(engine: FakeEngine, clock: ManualClock, **policy) -> Batcher:
    """A started batcher on ``clock``: batches of up to 4, no wait, no early start, queue 16 unless given."""
    policy = {"max_batch_samples": 4, "max_wait_s": 0.0, "max_queue_samples": 16, "early_start": False, **policy}
    b = Batcher(engine, BatchPolicy(**policy), clock=clock)
    clock._batchers.append(b)
    return b.start()


def first_batch_takes_4s(b: Batcher, engine: FakeEngine, clock: ManualClock):
    """Run one 1-sample batch that takes 4 s of ``clock``; the cost model learns from it."""
    first = hold_on(b, engine, "r1", 1)
    clock.advance(4.0)
    engine.release()
    res = first.result(5)
    engine.started.clear()
    return res


def test_a_latency_budget_sheds_what_would_be_answered_late(engine):
    clock = ManualClock()
    b = clocked(engine, clock, latency_budget_s=10.0)
    with serving(b, engine):
        # no cost model yet: admitted by the queue bound alone; its batch "takes" 4 s of the clock
        assert first_batch_takes_4s(b, engine, clock).compute_s == pytest.approx(4.0)
        # a 1-sample batch runs; one more fits (4 s left + 4 s = 8 s <= 10 s)
        running = hold_on(b, engine, "r1", 2)
        queued = b.submit("r2", make_job(3))
        # a second queued sample makes the next batch 2 samples (8 s, an upper bound): 12 s > 10 s
        with pytest.raises(Overloaded, match=r"expects to answer this request in 12.00 s, past its latency "
                                             r"budget of 10 s; retry after 2.00 s") as shed:
            b.submit("r3", make_job(4))
        assert shed.value.retry_after_s == pytest.approx(2.0)
        # 3 s later its own budget would allow it (1 + 8 = 9 s), but the queued request's would not
        clock.advance(3.0)
        with pytest.raises(Overloaded, match="past its latency budget"):
            b.submit("r3", make_job(4))
        assert b.queue_depth == (1, 1) and b.shed_over_budget == 2
        clock.advance(1.0)
        engine.release()
        assert running.result(5).occupied.shape[0] == 1 and queued.result(5).occupied.shape[0] == 1
    assert [markers(batch) for batch in engine.batches] == [[1], [2], [3]]


def test_without_a_budget_the_queue_bound_alone_decides(engine):
    clock = ManualClock()
    b = clocked(engine, clock)
    with serving(b, engine):
        first_batch_takes_4s(b, engine, clock)
        engine.hold()
        futs = [b.submit("r1", make_job(2))]
        wait_started(engine)
        futs += [b.submit(f"r{k}", make_job(k)) for k in range(3, 6)]  # would be 4 + 12 s: no budget, admitted
        engine.release()
        assert all(f.result(5) is not None for f in futs)


def test_answers_later_than_expected_make_the_budget_check_stricter(engine):
    clock = ManualClock()
    b = clocked(engine, clock, latency_budget_s=10.0)
    with serving(b, engine):
        first_batch_takes_4s(b, engine, clock)
        # admitted at t0 expecting its answer at t0 + 4 s; the batch takes 6 s: 2 s late
        late = hold_on(b, engine, "r1", 2)
        clock.advance(6.0)
        engine.release()
        late.result(5)
        engine.started.clear()
        # cost of a 1-sample batch now 0.7 * 4 + 0.3 * 6 = 4.6 s, slack 0.3 * 2 = 0.6 s
        hold_on(b, engine, "r1", 3)
        b.submit("r2", make_job(4))  # 4.6 + 4.6 + 0.6 = 9.8 s: fits
        with pytest.raises(Overloaded, match=r"answer this request in 14.40 s"):  # 4.6 + 9.2 + 0.6
            b.submit("r3", make_job(5))


def test_seeded_costs_let_the_budget_admit_a_batch_size_not_yet_seen(engine):
    clock = ManualClock()
    b = clocked(engine, clock, latency_budget_s=10.0)
    with serving(b, engine):
        b.seed_cost(1, 30, 4.0)  # what the server's start-up profile tells it
        b.seed_cost(2, 30, 5.0)
        hold_on(b, engine, "r1", 1)
        b.submit("r2", make_job(2))  # 4 s left + 4 s
        b.submit("r3", make_job(3))  # 4 s left + a 2-sample batch, 5 s (in proportion it would be 8 s: shed)
        with pytest.raises(Overloaded, match="past its latency budget"):
            b.submit("r4", make_job(4))  # 3 samples, above the largest size seen: 7.5 s in proportion
        assert b.queue_depth == (2, 2)


def test_an_idle_server_admits_a_request_whatever_its_estimate(engine):
    clock = ManualClock()
    b = clocked(engine, clock, latency_budget_s=1.0)
    with serving(b, engine):
        b.seed_cost(1, 30, 4.0)  # one sample takes 4 s: always over the 1 s budget
        engine.hold()
        first = b.submit("r1", make_job(1))  # idle and empty: admitted, or the server would never run again
        wait_started(engine)
        with pytest.raises(Overloaded, match="past its latency budget"):
            b.submit("r2", make_job(2))  # while it runs, the budget sheds
        clock.advance(4.0)
        engine.release()
        first.result(5)
        engine.started.clear()
        assert b.submit("r2", make_job(2)).result(5) is not None  # idle again: admitted


def test_requests_expired_by_a_shed_submit_are_still_answered(engine):
    clock = ManualClock()
    b = clocked(engine, clock, max_queue_samples=2)
    with serving(b, engine):
        hold_on(b, engine, "rA", 1)
        doomed = b.submit("rB", make_job(2), deadline_s=1.0)
        b.submit("rD", make_job(3))
        clock.advance(2.0)
        with pytest.raises(Overloaded, match="queue is full"):
            b.submit("rD", make_job(4, n_samples=2))  # takes rB's expired request off the queue, then is shed
        with pytest.raises(DeadlineExceeded):
            doomed.result(2)  # answered, not lost


class CostedEngine(FakeEngine):
    """A fake engine whose batches take ``cost[samples]`` seconds of a manual clock."""

    def __init__(self, clock: ManualClock, cost: dict[int, float]) -> None:
        super().__init__()
        self.clock, self.cost = clock, cost

    def run(self, jobs):
        out = super().run(jobs)
        self.clock.advance(self.cost[sum(j.n_samples for j in jobs)])
        return out


def test_a_batch_that_grows_as_admitted_does_not_count_as_late():
    clock = ManualClock()
    cost = {1: 2.0, 2: 3.0, 3: 4.0}
    engine = CostedEngine(clock, cost)
    b = clocked(engine, clock, latency_budget_s=10.0)
    with serving(b, engine):
        for n, s in cost.items():
            b.seed_cost(n, 30, s)
        first = hold_on(b, engine, "r0")
        # behind the running 2 s batch: r1 alone expects 2 + 2 s; r2 and r3 join its batch, which then
        # takes 4 s, as the cost model said when it admitted r3. Nobody came late against that estimate
        futs = [b.submit(f"r{k}", make_job(k)) for k in (1, 2, 3)]
        engine.release()
        assert first.result(5).compute_s == pytest.approx(2.0)
        assert [f.result(5).batch_samples for f in futs] == [3, 3, 3]
        assert futs[0].result(5).compute_s == pytest.approx(4.0)
        assert b._slack_s == pytest.approx(0.0)  # r1's first expectation (4 s) would make it 0.3 * 2 s


@pytest.mark.parametrize(("budget", "starts_at_once"), [(6.0, True), (10.0, False)])
def test_a_batch_waits_for_rejoining_robots_only_while_the_budget_has_room(budget, starts_at_once):
    """Early start waits ``wait_fraction`` of a batch time after the engine frees up, for robots just
    answered to rejoin; under a latency budget that no second sample fits, the wait gains nothing."""
    clock = ManualClock()
    engine = CostedEngine(clock, {1: 4.0, 2: 7.0})
    b = clocked(engine, clock, early_start=True, wait_fraction=1.0, latency_budget_s=budget)
    with serving(b, engine):
        b.seed_cost(2, 30, 7.0)
        for k in range(4):  # r1 and r2 become active robots (two requests each); batches of 1 take 4 s
            clock.advance(4.0)  # each comes after the rejoin wait, so it starts at once
            b.submit(f"r{1 + k % 2}", make_job(k)).result(5)
        engine.started.clear()
        fut = b.submit("r1", make_job(9))  # r2 has nothing queued: it may be about to rejoin
        # a 2-sample batch would be answered 7 s after now: within a 10 s budget, past a 6 s one
        assert engine.started.wait(0.5) is starts_at_once
        if not starts_at_once:
            clock.advance(4.0)  # the wait (1.0 x the 4 s batch time) passes
        assert fut.result(5).batch_samples == 1


@pytest.mark.parametrize(("scale", "budget", "admitted"), [
    (1.0, {"latency_budget_batches": 2.5}, 3), (3.5, {"latency_budget_batches": 2.5}, 3),
    (1.0, {"latency_budget_s": 4.5}, 4), (3.5, {"latency_budget_s": 4.5}, 0)])
def test_a_budget_in_batch_times_admits_alike_on_a_slower_machine(scale, budget, admitted):
    """The same traffic on a machine ``scale`` times slower: a budget in full-batch times (2.5 x the 2-sample
    batch) admits the same requests; one in seconds admits everything on one machine and nothing on the other."""
    clock = ManualClock()
    engine = CostedEngine(clock, {1: 1.0 * scale, 2: 1.5 * scale, 3: 2.5 * scale})
    b = clocked(engine, clock, max_batch_samples=2, **budget)
    with serving(b, engine):
        b.seed_cost(1, 30, 1.0 * scale)
        b.seed_cost(2, 30, 1.5 * scale)
        engine.hold()
        b.submit("r0", make_job(0))  # an idle server always takes one
        wait_started(engine)
        got, shed = [], []
        for k in range(1, 6):  # 1 s (scaled) left in the running batch, then batches of 2
            try:
                got.append(b.submit(f"r{k}", make_job(k)))
            except Overloaded as exc:
                shed.append(str(exc))
        assert len(got) == admitted
        if shed and "latency_budget_batches" in budget:
            assert f"budget of {3.75 * scale:.3g} s" in shed[0]  # 2.5 x the 1.5 s (scaled) batch


def test_a_policy_takes_one_kind_of_budget():
    with pytest.raises(ValueError, match="not both"):
        BatchPolicy(latency_budget_s=4.0, latency_budget_batches=2.0)
    with pytest.raises(ValueError, match="latency_budget_batches"):
        BatchPolicy(latency_budget_batches=0.5)
