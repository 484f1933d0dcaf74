"""How much ``occdiff eval paper`` does: the sizes that decide its run time on a 2-core CPU.

:data:`FULL` is the committed report; the sample-step budget holds a many-step model to a bounded
run time (see the report's "Sizes and run time"). :data:`QUICK` is the end-to-end smoke run of the
tests, with a tiny model. Every size is stated in the report it produces; run times on a 2-core CPU
are in ``bench/results/runtimes.md``.

Worlds (:attr:`PaperPlan.worlds`):

- ``env1``, ``env2``: the paper's two environments, built by :func:`occdiff.sim.buildings.make_world`
  (a long hallway with classroom cut-outs and one right turn; a square of four hallways);
- ``heldout``: a procedural building from a seed no training set uses (:func:`heldout_world_seed`);
- ``file``: another such building written to an OctoMap ``.bt`` file and loaded back through
  :func:`occdiff.sim.loaders.load_world` (a map in a real file format, with a derived plan and a
  greedy tour, as a recorded map would get).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from occdiff.shared.errors import ConfigError

__all__ = ["FULL", "QUICK", "WORLD_KINDS", "PaperPlan", "heldout_world_seed"]

WORLD_KINDS = ("env1", "env2", "heldout", "file")

# Procedural buildings of evaluation: dataset seed 990 (world_seed(990, w) = 990_000_000 + w), a seed no
# `occdiff data generate` run of this project uses (data/v1: seed 0, data/train-s1: seed 1).
_HELDOUT_DATASET_SEED = 990

# shares of the sample-step budget: the paper's two environments count double
_BUDGET_WEIGHT = {"env1": 2, "env2": 2, "heldout": 1, "file": 1}


def heldout_world_seed(kind: str, seed: int) -> int:
    """The procedural building seed of world kind ``"heldout"`` / ``"file"`` for run seed ``seed``."""
    offset = {"heldout": 0, "file": 1}[kind]
    return _HELDOUT_DATASET_SEED * 1_000_000 + 2 * int(seed) + offset


@dataclass(frozen=True)
class PaperPlan:
    """Sizes of one report run.

    Attributes:
        name: ``"full"`` or ``"quick"``.
        worlds: world kinds driven (see the module docstring), in order.
        max_poses: at most this many poses per world kind (0.5 m apart along the world's tour; more than
            the tour has: the whole tour).
        sample_step_budget: diffusion sample-steps (samples x steps) the runs may spend in all; each
            world gets a share in proportion to its ``max_poses`` and drives fewer poses when its share
            runs out first (:meth:`poses_for`). It keeps the run time of a many-step model bounded.
            Shares: env1 and env2 (the paper's environments) twice the held-out buildings'.
        predict_every: poses between prediction rounds.
        rc_samples, fc_samples: samples per robot- / frontier-centric cube (the paper: 3-5 per pose).
        n_frontiers: frontier cubes per round at most (the paper's n_max).
        lidar_columns: LiDAR columns per revolution (64 beams each; the OS1-64 has 1024).
        steps, sampler: diffusion steps and sampler of the runs (None: the model card's defaults).
        timing_presets: Table I rows: ``"paper"``, ``"cpu"``, ``"tiny"`` (random-init weights unless the
            model is of that preset) or ``"model"`` (the model given).
        timing_steps: steps of Table I's "full inference" (the paper: 30).
        timing_repeats: timed repeats per Table I measurement (the median is reported).
        timing_batch: batch size of the per-sample throughput column (0: skip it).
        e2e_requests: end-to-end requests timed per Table I row.
        sweep_samplers, sweep_steps: the quality-vs-steps grid.
        sweep_cubes: cubes per kind (RC, FC) of the grid, taken from the runs.
        pmf_world: the world of Fig. 7 (the paper's is environment 2).
        examples: Fig. 6-like example renderings.
    """

    name: str
    worlds: tuple[str, ...]
    max_poses: dict[str, int]
    sample_step_budget: int
    predict_every: int
    rc_samples: int
    fc_samples: int
    n_frontiers: int
    lidar_columns: int
    steps: int | None
    sampler: str | None
    timing_presets: tuple[str, ...]
    timing_steps: int
    timing_repeats: int
    timing_batch: int
    e2e_requests: int
    sweep_samplers: tuple[str, ...]
    sweep_steps: tuple[int, ...]
    sweep_cubes: int
    pmf_world: str = "env2"
    examples: int = 3
    notes: tuple[str, ...] = field(default_factory=tuple)

    def __post_init__(self) -> None:
        bad = [w for w in self.worlds if w not in WORLD_KINDS]
        if bad or not self.worlds or len(set(self.worlds)) != len(self.worlds):
            raise ConfigError(f"worlds must be distinct names among {list(WORLD_KINDS)}, got {list(self.worlds)}",
                              field="worlds")
        missing = [w for w in self.worlds if w not in self.max_poses]
        if missing:
            raise ConfigError(f"max_poses has no entry for {missing}", field="max_poses")
        for name in ("predict_every", "rc_samples", "fc_samples", "n_frontiers", "lidar_columns", "timing_steps",
                     "timing_repeats", "e2e_requests"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{name} must be an int >= 1, got {v!r}", field=name)
        if any(not isinstance(v, int) or v < 2 for v in self.max_poses.values()):
            raise ConfigError(f"max_poses must be ints >= 2, got {self.max_poses}", field="max_poses")
        if self.steps is not None and (not isinstance(self.steps, int) or self.steps < 1):
            raise ConfigError(f"steps must be an int >= 1 or None, got {self.steps!r}", field="steps")
        if self.pmf_world not in self.worlds:
            raise ConfigError(f"pmf_world {self.pmf_world!r} is not among the worlds {list(self.worlds)}",
                              field="pmf_world")
        if any(s < 1 for s in self.sweep_steps) or self.sweep_cubes < 1 or self.timing_batch < 0:
            raise ConfigError("sweep_steps must be >= 1, sweep_cubes >= 1 and timing_batch >= 0", field="sweep_steps")

    def poses_for(self, steps: int) -> dict[str, int]:
        """Poses per world for a model sampled with ``steps`` steps (see :attr:`sample_step_budget`)."""
        per_round = (self.rc_samples + self.n_frontiers * self.fc_samples) * max(1, steps)
        total = sum(_BUDGET_WEIGHT[w] for w in self.worlds)
        out = {}
        for w in self.worlds:
            rounds = int(self.sample_step_budget * _BUDGET_WEIGHT[w] / total // per_round)
            out[w] = max(2, min(self.max_poses[w], rounds * self.predict_every))
        return out

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["worlds"], d["timing_presets"] = list(self.worlds), list(self.timing_presets)
        d["sweep_samplers"], d["sweep_steps"] = list(self.sweep_samplers), list(self.sweep_steps)
        d["notes"] = list(self.notes)
        return d


FULL = PaperPlan(
    name="full",
    worlds=("env1", "env2", "heldout", "file"),
    # 5 samples per cube; a 2-step model gets whole tours of env1 (355 poses) and env2 (281) and 264 of the
    # held-out buildings' ~475; a 30-step model's budget shares give it 32 / 32 / 16 / 16 poses
    max_poses={"env1": 360, "env2": 290, "heldout": 480, "file": 480},
    sample_step_budget=12_000,
    predict_every=4,
    rc_samples=5,
    fc_samples=5,
    n_frontiers=2,
    lidar_columns=1024,
    steps=None,
    sampler=None,
    timing_presets=("paper", "cpu"),
    timing_steps=30,
    timing_repeats=3,
    timing_batch=8,
    e2e_requests=3,
    sweep_samplers=("ddpm", "ddim", "dpmsolver"),
    sweep_steps=(1, 2, 5, 10, 30),
    sweep_cubes=2,
)

QUICK = PaperPlan(
    name="quick",
    worlds=("env2", "file"),
    max_poses={"env2": 5, "file": 3},
    sample_step_budget=1_000,
    predict_every=4,
    rc_samples=2,
    fc_samples=2,
    n_frontiers=1,
    lidar_columns=256,
    steps=2,
    sampler="ddim",
    timing_presets=("model",),
    timing_steps=2,
    timing_repeats=1,
    timing_batch=0,
    e2e_requests=2,
    sweep_samplers=("ddpm", "ddim", "dpmsolver"),
    sweep_steps=(1, 2),
    sweep_cubes=1,
    examples=1,
)
