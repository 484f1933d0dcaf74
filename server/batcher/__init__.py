"""The dynamic batcher: one bounded queue in front of one engine, run by one worker thread.

Both front-ends (HTTP and Zenoh) :meth:`Batcher.submit` a :class:`~occdiff.server.jobs.Job` and get a
:class:`concurrent.futures.Future` of a :class:`BatchResult`. The worker forms a batch and runs
``engine.run`` on it:

- **grouping**: a batch holds jobs of one ``(sampler, steps)`` group, since one scheduler steps them all;
- **size or wait**: it starts as soon as it holds ``max_batch_samples`` samples, or ``max_wait_s`` after
  its oldest request was queued, whichever comes first, or at once when every recently active robot
  already has a request waiting (``early_start``: more waiting would only add latency); while robots are
  still expected, a batch also waits until ``wait_fraction`` of a batch's compute time has passed since the
  engine became free, so robots just answered can rejoin (closed-loop robots stay in one batch), unless
  the latency budget has no room for one more sample in it;
- **fairness**: requests queue per robot and a batch is filled round-robin, one request per robot per pass;
  the group is chosen by the robot whose turn it is, and served robots move to the back of the rotation;
- **deadlines**: a request whose deadline passes while it waits is answered
  :class:`~occdiff.shared.errors.DeadlineExceeded` and never computed;
- **shedding**: the queue holds at most ``max_queue_samples`` samples (one request always fits an empty
  queue); past that, :meth:`submit` raises :class:`~occdiff.shared.errors.Overloaded` at once with a
  ``retry_after_s`` estimate, unless the submitting robot holds less of the queue than the biggest holder,
  whose newest request is then evicted (answered ``Overloaded``) to make room;
- **latency budget** (optional, ``latency_budget_s`` seconds, or ``latency_budget_batches`` times the cost
  model's time for one full batch at the request's steps, which carries over between machines and step
  counts): a request is admitted only if the batcher expects to
  answer it, and every request already queued, within the budget of its arrival. The expectation comes from
  a cost model fitted online to the batches computed so far (seconds per step at each batch size, ``a + b
  m`` between sizes seen): the time left in the running batch plus the next batch with this request in it.
  Under overload this sheds at once what would have waited too long and keeps batches at the size whose
  wait + compute fits, instead of holding every admitted request for a full batch and then another;
- **isolation**: a batch the engine raises on runs again job by job (:func:`~occdiff.server.jobs.run_isolated`),
  so one job it cannot run fails alone (:class:`~occdiff.shared.errors.ServerInternal`) and its companions
  get their answers;
- **drain**: :meth:`close` refuses new work (:class:`~occdiff.shared.errors.ShuttingDown`), finishes what
  is queued and running, then stops the worker.

No I/O, no metrics library: the caller passes a clock and an ``observer`` to learn about batches.

Modules: ``policy`` (:class:`BatchPolicy`), ``cost_model`` (:class:`BatchCostModel`, behind the latency
budget), ``results`` (what callers and observers get), ``worker`` (:class:`Batcher`: the queue, batch
forming, deadlines, shedding and admission).
"""

from occdiff.server.batcher.cost_model import BatchCostModel
from occdiff.server.batcher.policy import BatchPolicy
from occdiff.server.batcher.results import BatchObserver, BatchReport, BatchResult
from occdiff.server.batcher.worker import Batcher

__all__ = ["BatchCostModel", "BatchObserver", "BatchPolicy", "BatchReport", "BatchResult", "Batcher"]
