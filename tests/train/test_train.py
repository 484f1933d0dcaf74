"""Training: the learning-rate schedule, the data reader, and real two-step runs on the tiny preset."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from occdiff.cli import main  # noqa: E402
from occdiff.model.unet import CARD_FILE, load_model  # noqa: E402
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN, CubeGeometry  # noqa: E402
from occdiff.shared.errors import DataError, FieldValueError, ModelError  # noqa: E402
from occdiff.train.data import augment_batch, hide_observations, load_cubes  # noqa: E402
from occdiff.train.trainer import TrainConfig, lr_at, train  # noqa: E402

GEO = CubeGeometry(shape=(5, 16, 16), voxel_size=0.1, z_below=0.3)


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _cubes(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Floor + one wall per cube as truth; the observation keeps a random half of it."""
    truth = np.full((n, *GEO.shape), FREE, dtype=np.uint8)
    truth[:, 0] = OCCUPIED
    for i in range(n):
        truth[i, :, int(rng.integers(2, 14)), :] = OCCUPIED
    observed = truth.copy()
    observed[:, :, :, 8:] = UNKNOWN
    return truth, observed


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("data")
    rng = np.random.default_rng(0)
    for split, n in (("train", 6), ("val", 4)):
        (root / split).mkdir()
        truth, observed = _cubes(n, rng)
        np.savez_compressed(root / split / "shard-00000.npz", truth=truth, observed=observed,
                            origin=np.zeros((n, 3), np.int64), world=np.arange(n, dtype=np.int32),
                            kind=(np.arange(n) % 2).astype(np.uint8))
    manifest = {"format": "occdiff-dataset/1", "geometry": GEO.to_dict(), "version": 1}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


def test_lr_warms_up_then_follows_a_cosine() -> None:
    cfg = TrainConfig(data=Path("."), out=Path("m"), steps=1500, warmup_steps=500, lr=1e-4, lr_start=1e-6)
    assert lr_at(0, cfg) == pytest.approx(1e-6)
    assert lr_at(250, cfg) == pytest.approx((1e-6 + 1e-4) / 2)
    assert lr_at(500, cfg) == pytest.approx(1e-4)
    assert lr_at(1000, cfg) == pytest.approx(0.5e-4)
    assert lr_at(1500, cfg) == pytest.approx(0.0, abs=1e-12)
    assert lr_at(5000, cfg) == pytest.approx(0.0, abs=1e-12)


def test_config_rejects_bad_values() -> None:
    with pytest.raises(FieldValueError, match="prediction_type"):
        TrainConfig(data=Path("."), out=Path("m"), prediction_type="x0")
    with pytest.raises(FieldValueError, match="batch_size"):
        TrainConfig(data=Path("."), out=Path("m"), batch_size=0)
    with pytest.raises(FieldValueError, match="clipped"):
        TrainConfig(data=Path("."), out=Path("m"), loss="clipped", prediction_type="epsilon")
    with pytest.raises(FieldValueError, match="init_from"):
        TrainConfig(data=Path("."), out=Path("m"), resume=True, init_from=Path("x"))
    with pytest.raises(FieldValueError, match="geometric_prior") as exc:
        TrainConfig(data=Path("."), out=Path("m"), prior_skip=0.5, prediction_type="sample",
                    model_type="conditioned")
    assert exc.value.field == "prior_skip"
    with pytest.raises(FieldValueError, match="t_min"):
        TrainConfig(data=Path("."), out=Path("m"), t_min=1000)
    with pytest.raises(FieldValueError, match="precision"):
        TrainConfig(data=Path("."), out=Path("m"), precision="fp8")


def test_load_cubes_roundtrips_and_filters(dataset: Path) -> None:
    s = load_cubes(dataset, "train")
    assert len(s) == 6 and s.shape == GEO.shape
    truth, occ, free = s.batch([0, 3])
    with np.load(dataset / "train" / "shard-00000.npz") as z:
        assert np.array_equal(truth, z["truth"][[0, 3]] == OCCUPIED)
        assert np.array_equal(occ, z["observed"][[0, 3]] == OCCUPIED)
        assert np.array_equal(free, z["observed"][[0, 3]] == FREE)
        assert np.array_equal(s.observed_ternary([1]), z["observed"][[1]])
    assert len(load_cubes(dataset, "train", kinds=("fc",))) == 3
    assert len(load_cubes(dataset, "train", limit=4)) == 4
    with pytest.raises(DataError, match="no shard"):
        load_cubes(dataset, "test")
    with pytest.raises(DataError, match="unknown cube kind"):
        load_cubes(dataset, "train", kinds=("sideways",))


def test_augment_keeps_truth_and_observation_aligned() -> None:
    rng = np.random.default_rng(1)
    a = rng.random((8, 3, 16, 16)) < 0.3
    b = a.copy()
    ra, rb = augment_batch((a, b), rng)
    assert np.array_equal(ra, rb) and not np.array_equal(ra, a)
    assert np.array_equal(ra.sum(axis=(1, 2, 3)), a.sum(axis=(1, 2, 3)))  # a permutation of voxels
    occ, free = hide_observations(a, ~a, rng, 1.0)
    assert (occ <= a).all() and (free <= ~a).all() and (occ | free).sum() < a.size


@pytest.mark.slow
def test_two_step_tiny_run_writes_a_loadable_model_and_resumes(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "tiny-model"
    ckpt = tmp_path / "ckpt" / "checkpoint.pt"
    cond = ("observed_occupied", "observed_free", "geometric_prior")
    cfg = TrainConfig(data=dataset, out=out, preset="tiny", model_type="conditioned", prediction_type="sample",
                      steps=2, batch_size=2, warmup_steps=1, checkpoint=ckpt, eval_every=2, eval_cubes=2,
                      eval_steps=2, observed_weight=0.1, hide_prob=0.5, command="test", condition=cond, crop=8,
                      timestep_spacing="trailing", loss="clipped")
    summary = train(cfg, progress=False)
    assert summary["step"] == 2 and len(summary["evals"]) == 1
    unet, card = load_model(out)
    assert card.preset == "tiny" and card.model_type == "conditioned" and card.prediction_type == "sample"
    assert card.training["steps"] == 2 and card.training["command"] == "test"
    assert card.cube_geometry == GEO and -1.0 < card.threshold < 1.0
    assert card.training["val_curve"][0]["step"] == 2
    assert (out / "loss_curve.png").stat().st_size > 1000 and ckpt.exists()
    assert next(unet.parameters()).dtype == torch.float32  # fp16 on disk, float32 when loaded
    assert card.condition == cond and card.scheduler["timestep_spacing"] == "trailing"
    assert card.training["crop"] == 8 and card.training["train_cubes"] == 6
    # the server's engine runs what training wrote, keeping every observation
    from occdiff.server.engine import Engine

    with np.load(dataset / "val" / "shard-00000.npz") as z:
        observed = z["observed"][0]
    pred = Engine.from_dir(out, device="cpu", threads=1).predict_cube(observed, steps=2, sampler="ddim")
    assert pred.shape == (1, *GEO.shape)
    assert pred[0][observed == OCCUPIED].all() and not pred[0][observed == FREE].any()
    # resume from the checkpoint: one more step, same history
    more = train(TrainConfig(**{**vars(cfg), "steps": 3, "resume": True, "eval_every": 0}), progress=False)
    assert more["step"] == 3 and more["steps_this_run"] == 1
    # continue from the model dir's weights (the committed-weights path)
    again = train(TrainConfig(**{**vars(cfg), "steps": 4, "init_from": out, "out": tmp_path / "m2",
                                 "eval_every": 0, "checkpoint": tmp_path / "c2.pt"}), progress=False)
    assert again["step"] == 4
    card2 = json.loads((tmp_path / "m2" / CARD_FILE).read_text())
    assert len(card2["training"]["segments"]) == 3
    with pytest.raises(ModelError, match="conditioned"):
        train(TrainConfig(**{**vars(cfg), "model_type": "unconditional", "condition": None, "init_from": out,
                             "steps": 5,
                             "out": tmp_path / "m3", "eval_every": 0}), progress=False)


@pytest.mark.slow
def test_cli_trains_unconditional_epsilon(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "cli-model"
    rc = main(["train", "--data", str(dataset), "--out", str(out), "--preset", "tiny", "--steps", "2",
               "--batch-size", "2", "--checkpoint", str(tmp_path / "ck.pt"), "--no-progress", "--threads", "1"])
    assert rc == 0
    _, card = load_model(out)
    assert card.model_type == "unconditional" and card.prediction_type == "epsilon"
    assert card.training["optimizer"]["lr_start"] == 1e-6 and card.training["optimizer"]["warmup_steps"] == 500
    assert main(["train", "--data", str(tmp_path / "none"), "--out", str(out), "--preset", "tiny"]) == 2


@pytest.mark.slow
def test_cli_trains_a_prior_skip_model_in_bf16_at_high_t(dataset: Path, tmp_path: Path,
                                                         requires_cpu_bf16: None) -> None:
    out = tmp_path / "skip-model"
    rc = main(["train", "--data", str(dataset), "--out", str(out), "--preset", "tiny", "--steps", "2",
               "--batch-size", "2", "--model-type", "conditioned", "--prediction-type", "sample",
               "--condition", "observed_occupied,observed_free,geometric_prior", "--prior-skip", "0.5",
               "--t-min", "900", "--precision", "bf16", "--checkpoint", str(tmp_path / "ck.pt"),
               "--no-progress", "--threads", "1"])
    assert rc == 0
    unet, card = load_model(out)
    assert card.prior_skip == 0.5 and card.training["loss"]["t_min"] == 900
    assert card.training["precision"] == "bf16 autocast"
    # the output convolution started at zero and moved by two small steps only
    assert float(unet.conv_out.weight.detach().float().abs().max()) < 1e-3  # random init: ~0.12
    # continuing needs the same skip
    rc = main(["train", "--data", str(dataset), "--out", str(tmp_path / "m2"), "--preset", "tiny", "--steps", "3",
               "--batch-size", "2", "--model-type", "conditioned", "--prediction-type", "sample",
               "--condition", "observed_occupied,observed_free,geometric_prior", "--init-from", str(out),
               "--checkpoint", str(tmp_path / "ck2.pt"), "--no-progress", "--threads", "1"])
    assert rc == 2


def test_cli_refuses_bf16_training_on_a_cpu_without_it(dataset: Path, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("OCCDIFF_CPU_BF16", "0")  # the no-bf16 path, on any CPU
    rc = main(["train", "--data", str(dataset), "--out", str(tmp_path / "m"), "--preset", "tiny", "--steps", "1",
               "--batch-size", "2", "--precision", "bf16", "--checkpoint", str(tmp_path / "ck.pt"),
               "--no-progress", "--threads", "1"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--precision bf16 cannot run on cpu" in err[0]
    assert not (tmp_path / "m").exists()


def test_validation_runs_the_stochastic_sampler_the_model_is_served_with(dataset: Path) -> None:
    from occdiff.model.sampler import row_generators, sample_inpainting
    from occdiff.model.unet import build_unet, make_card
    from occdiff.train.validation import ValidationSet, inpaint, validate

    torch.manual_seed(0)
    unet = build_unet("tiny", geometry=GEO)
    val = ValidationSet.load(dataset, 2)
    _, occ, free = val.cubes["fc"]
    card = make_card("t", "tiny", geometry=GEO)
    a = inpaint(unet, card, occ, free, steps=3, seed=1, sampler="ddpm")
    b = inpaint(unet, card, occ, free, steps=3, seed=1, sampler="ddpm")
    c = inpaint(unet, card, occ, free, steps=3, seed=1, sampler="ddim")
    assert np.array_equal(a, b) and not np.array_equal(a, c)  # seeded, and not DDIM's deterministic path
    assert np.all(a[occ] == 1.0) and np.all(a[free] == -1.0)
    # the very sampler the server runs: its thresholded output is the values above the card's threshold
    with torch.inference_mode():
        served = sample_inpainting(unet, card, torch.from_numpy(occ), torch.from_numpy(free),
                                   row_generators(1, len(occ), torch.device("cpu")), steps=3, sampler="ddpm")
    assert np.array_equal(served.numpy(), np.where(occ | free, occ, a > card.threshold))
    res = validate(unet, card, val, steps=2, seed=0, sampler="ddpm")
    assert -1.0 < res["threshold"] < 1.0 and 0.0 <= res["fc"] <= 1.0
    with pytest.raises(FieldValueError, match="eval_sampler"):
        TrainConfig(data=Path("."), out=Path("m"), eval_sampler="euler")


def test_the_card_records_the_training_data_ranges() -> None:
    from occdiff.train.trainer import training_ranges

    old = {"params": {}}  # a dataset made before the robustness parameters existed
    mixed = {"params": {"sensor_height": [0.3, 1.6], "yaw_deg": [0.0, 90.0], "source_voxel": [0.05, 0.2],
                        "dropout": [0.0, 0.2], "occupied_only": 0.2}}
    r = training_ranges([mixed, old])
    assert r["sensor_height_m"] == [0.3, 1.6] and r["yaw_deg"] == [0.0, 90.0]
    assert r["source_voxel_m"] == [0.05, 0.2] and r["occupied_only_share"] == [0.0, 0.2]
    assert r["glass"] == [0.0, 0.0] and training_ranges([{"params": {"glass": [0.1, 0.4]}}])["glass"] == [0.1, 0.4]
    assert training_ranges([old])["sensor_height_m"] == [0.9, 1.1]
    assert r["shear_deg"] == [0.0, 0.0] and training_ranges([{"params": {"shear_deg": [0, 30]}}])["shear_deg"] == [0, 30]
    assert r["tour_poses"] == [100.0, 100.0]
    assert r["pose_noise_m"] == [0.0, 0.0] and r["angle_noise_deg"] == [0.0, 0.0]
    noisy = training_ranges([{"params": {"pose_noise": [0.0, 0.05], "angle_noise": [0.5, 1.0]}}, old])
    assert noisy["pose_noise_m"] == [0.0, 0.05] and noisy["angle_noise_deg"] == [0.0, 1.0]
    assert training_ranges([{"params": {"max_poses": 60}}, {"params": {"max_poses": 400}}])["tour_poses"] == [60, 400]
    from occdiff.sim.dataset import DatasetParams
    from occdiff.train.trainer import _DATASET_DEFAULTS, _DEFAULT_TOUR_POSES

    # what the trainer assumes for old datasets is what the simulator generated them with
    assert {k: tuple(getattr(DatasetParams(), k)) for k in _DATASET_DEFAULTS} == _DATASET_DEFAULTS
    assert DatasetParams().max_poses == _DEFAULT_TOUR_POSES


def test_ema_follows_the_warm_up_schedule_and_resumes_on_it() -> None:
    import torch

    from occdiff.train.trainer import _ema, _ema_step

    m = torch.nn.Linear(1, 1, bias=False)
    with torch.no_grad():
        m.weight.fill_(0.0)
    ema = _ema(m, 0.5)
    want = 0.0
    for step, value in enumerate([4.0, 8.0, 2.0, 6.0]):
        with torch.no_grad():
            m.weight.fill_(value)
        _ema_step(ema, m, step)
        # decay_t = min(0.5, (1 + t) / (10 + t)), and the very first step takes the weights as they are
        d = 0.0 if step == 0 else min(0.5, (1 + step) / (10 + step))
        want = d * want + (1 - d) * value
        assert float(ema.shadow_params[0]) == pytest.approx(want)
    # a run resumed from the shadow and the step continues the same schedule
    again = _ema(m, 0.5)
    again.shadow_params = [p.clone() for p in ema.shadow_params]
    with torch.no_grad():
        m.weight.fill_(10.0)
    _ema_step(again, m, 4)
    d4 = min(0.5, 5 / 14)
    assert float(again.shadow_params[0]) == pytest.approx(d4 * want + (1 - d4) * 10.0)
    out = torch.nn.Linear(1, 1, bias=False)
    again.copy_to(out.parameters())
    assert float(out.weight.detach()) == pytest.approx(d4 * want + (1 - d4) * 10.0)


def test_energy_score_prefers_the_right_spread_to_the_mean() -> None:
    """A strictly proper score: draws from the target's own distribution score lower than the mean
    returned twice, which is what an MSE-trained model returns."""
    from occdiff.train.trainer import energy_score

    g = torch.Generator().manual_seed(0)
    target = torch.randn((64, 200), generator=g)
    weight = torch.ones_like(target)
    right = energy_score(torch.randn((64, 200), generator=g), torch.randn((64, 200), generator=g), target, weight)
    mean = energy_score(torch.zeros_like(target), torch.zeros_like(target), target, weight)
    assert float(right) < 0.8 < 0.95 < float(mean)
    # weights: voxels of weight 0 do not count
    off = weight.clone()
    off[:, 100:] = 0
    wild = target.clone()
    wild[:, 100:] += 50
    assert float(energy_score(target, target, wild, off)) < 1e-3


@pytest.mark.parametrize(("repulsion", "spread", "seed", "margin_full", "margin_moved"),
                         [(0.5, 0.4, 1, 0.05, 0.05), (1.2, 1.6, 2, 0.03, 0.02)],
                         ids=["below-one-narrower", "above-one-wider"])
def test_repulsion_moves_the_least_spread(repulsion: float, spread: float, seed: int, margin_full: float,
                                          margin_moved: float) -> None:
    """Gaussian draws: with the draws' mutual distance weighed by 1 the truth's own spread beats ``spread``;
    weighed by ``repulsion``, ``spread`` beats it, near the least value's ``L / sqrt(2 - L^2)`` times the
    truth's (0.38 at 0.5, 1.60 at 1.2)."""
    from occdiff.train.trainer import energy_score

    g = torch.Generator().manual_seed(seed)
    target = torch.randn((64, 400), generator=g)
    weight = torch.ones_like(target)
    draws = {s: (s * torch.randn((64, 400), generator=g), s * torch.randn((64, 400), generator=g))
             for s in sorted((spread, 1.0))}
    full = {s: float(energy_score(*d, target, weight)) for s, d in draws.items()}
    moved = {s: float(energy_score(*d, target, weight, repulsion=repulsion)) for s, d in draws.items()}
    assert full[1.0] < full[spread] - margin_full
    assert moved[spread] < moved[1.0] - margin_moved


def test_per_voxel_energy_score_asks_each_voxel_to_spread_as_its_truth_varies() -> None:
    """Voxels occupied (+1) with their own probability p, else -1: draws at each voxel's own rate score lower
    per voxel (the CRPS) than the voxel's majority returned twice, than draws at one rate for all voxels, and
    than draws at half the right spread; voxels of weight 0 do not count."""
    from occdiff.train.trainer import energy_score

    g = torch.Generator().manual_seed(2)
    p = torch.rand((64, 400), generator=g)

    def draw(q: torch.Tensor) -> torch.Tensor:
        return torch.where(torch.rand(q.shape, generator=g) < q, 1.0, -1.0)

    target = draw(p)
    weight = torch.ones_like(target)
    right = float(energy_score(draw(p), draw(p), target, weight, distance="voxel"))
    majority = torch.where(p > 0.5, 1.0, -1.0)
    assert right < float(energy_score(majority, majority, target, weight, distance="voxel")) - 0.05
    flat = torch.full_like(p, float(p.mean()))
    assert right < float(energy_score(draw(flat), draw(flat), target, weight, distance="voxel")) - 0.05
    narrow = torch.where(p > 0.5, (1 + p) / 2, p / 2)  # halfway between the right rate and the majority
    assert right < float(energy_score(draw(narrow), draw(narrow), target, weight, distance="voxel")) - 0.01
    off = weight.clone()
    off[:, 200:] = 0
    wild = target.clone()
    wild[:, 200:] += 50
    assert float(energy_score(target, target, wild, off, distance="voxel")) < 1e-6


def test_patch_energy_score_is_the_per_voxel_score_at_one_voxel_and_the_rms_score_at_the_whole_cube() -> None:
    """The patch score's two ends are the other two distances, padding at the cube's far ends carries no
    weight, and in between it still prefers draws at each voxel's own rate to the majority returned twice."""
    from occdiff.train.trainer import energy_score

    g = torch.Generator().manual_seed(3)
    shape = (4, 1, 11, 20, 20)  # not a multiple of the patch side: the ends are padded
    first, second, target = (torch.randn(shape, generator=g) for _ in range(3))
    weight = torch.rand(shape, generator=g)
    weight[0, 0, :, :4] = 0.0

    def score(distance: str, patch: int = 8) -> float:
        return float(energy_score(first, second, target, weight, 0.8, distance, patch))

    assert score("patch", 1) == pytest.approx(score("voxel"), abs=1e-4)
    assert score("patch", 20) == pytest.approx(score("rms"), rel=1e-5)
    assert score("patch", 4) != pytest.approx(score("rms"), rel=1e-3)

    p = torch.rand((16, 1, 8, 16, 16), generator=g)

    def draw(q: torch.Tensor) -> torch.Tensor:
        return torch.where(torch.rand(q.shape, generator=g) < q, 1.0, -1.0)

    truth, ones = draw(p), torch.ones_like(p)
    right = float(energy_score(draw(p), draw(p), truth, ones, distance="patch", patch=4))
    majority = torch.where(p > 0.5, 1.0, -1.0)
    assert right < float(energy_score(majority, majority, truth, ones, distance="patch", patch=4)) - 0.05


def test_energy_distance_is_checked() -> None:
    base = {"data": Path("."), "out": Path("."), "model_type": "conditioned", "prediction_type": "sample"}
    gen = {"loss": "energy", "condition": ("observed_occupied", "observed_free", "noise")}
    assert TrainConfig(**base, **gen, energy_distance="voxel").energy_distance == "voxel"
    with pytest.raises(FieldValueError, match="energy_distance"):
        TrainConfig(**base, **gen, energy_distance="l2")
    with pytest.raises(FieldValueError, match="energy_distance"):
        TrainConfig(**base, loss="clipped", energy_distance="voxel")
    assert TrainConfig(**base, **gen, energy_distance="patch", energy_patch=4).energy_patch == 4
    for bad in (0, -2, 2.5, True):
        with pytest.raises(FieldValueError, match="energy_patch"):
            TrainConfig(**base, **gen, energy_distance="patch", energy_patch=bad)
    with pytest.raises(FieldValueError, match="energy_patch"):
        TrainConfig(**base, **gen, energy_distance="voxel", energy_patch=4)


def test_repulsion_is_checked() -> None:
    base = {"data": Path("."), "out": Path("."), "model_type": "conditioned", "prediction_type": "sample"}
    gen = {"loss": "energy", "condition": ("observed_occupied", "observed_free", "noise")}
    assert TrainConfig(**base, **gen, repulsion=0.5).repulsion == 0.5
    assert TrainConfig(**base, **gen, repulsion=1.2).repulsion == 1.2
    for bad in (-0.1, 1.5, 2 ** 0.5, float("nan"), float("inf")):
        with pytest.raises(FieldValueError, match="repulsion"):
            TrainConfig(**base, **gen, repulsion=bad)
    with pytest.raises(FieldValueError, match="repulsion"):
        TrainConfig(**base, loss="mse", condition=("observed_occupied", "observed_free"), repulsion=0.5)


def test_energy_loss_needs_a_noise_block() -> None:
    base = {"data": Path("."), "out": Path("."), "model_type": "conditioned", "prediction_type": "sample"}
    with pytest.raises(FieldValueError, match="noise"):
        TrainConfig(**base, loss="energy", condition=("observed_occupied", "observed_free"))
    with pytest.raises(FieldValueError, match="noise"):
        TrainConfig(**base, loss="mse", condition=("observed_occupied", "observed_free", "noise"))


@pytest.mark.slow
def test_an_energy_run_widens_a_model_into_a_generator(dataset: Path, tmp_path: Path) -> None:
    """--loss energy from an MSE model's weights: the first convolution gains the noise block, the
    widened network starts out computing what the old one did (up to a small term), and the engine
    serves the result with samples that differ."""
    from occdiff.model.unet import build_unet, model_input
    from occdiff.server.engine import Engine
    from occdiff.train.trainer import widen_for_noise

    cond = ("observed_occupied", "observed_free")
    mse = tmp_path / "mse"
    base = dict(data=dataset, preset="tiny", model_type="conditioned", prediction_type="sample", steps=2,
                batch_size=2, warmup_steps=1, command="test", crop=8, timestep_spacing="trailing", default_steps=2)
    train(TrainConfig(**base, out=mse, condition=cond, checkpoint=tmp_path / "a.pt"), progress=False)
    gen = tmp_path / "gen"
    summary = train(TrainConfig(**{**base, "steps": 4}, out=gen, condition=cond + ("noise",), loss="energy",
                                init_from=mse, checkpoint=tmp_path / "b.pt", lr=1e-3), progress=False)
    assert summary["step"] == 4 and summary["steps_this_run"] == 2 and np.isfinite(summary["last_loss"])
    old, _ = load_model(mse)
    new, card = load_model(gen)
    assert card.condition == cond + ("noise",) and card.training["loss"]["kind"].startswith("energy score")
    assert new.conv_in.weight.shape[1] == old.conv_in.weight.shape[1] + GEO.nz
    # the widening alone: with a zero noise block exactly the old network, with a drawn one nearly
    widened = build_unet("tiny", model_type="conditioned", geometry=GEO, condition=cond + ("noise",))
    widened.load_state_dict(widen_for_noise(old.state_dict(), widened, generator=torch.Generator().manual_seed(0)))
    widened.eval()
    x = torch.randn((1, *GEO.shape))
    occ = torch.zeros((1, *GEO.shape))
    with torch.inference_mode():
        a = old(model_input(x, occ, occ, "conditioned", condition=cond), 500).sample
        b = widened(model_input(x, occ, occ, "conditioned", condition=cond, noise=torch.zeros_like(x)), 500).sample
        c = widened(model_input(x, occ, occ, "conditioned", condition=cond, noise=torch.randn_like(x)), 500).sample
    assert torch.allclose(a, b, atol=1e-5)
    assert 0 < float((a - c).abs().mean()) < 0.1 * float(a.abs().mean())
    with np.load(dataset / "val" / "shard-00000.npz") as z:
        observed = z["observed"][0]
    engine = Engine.from_dir(gen, device="cpu", threads=1)
    pred = engine.predict_cube(observed, n_samples=4, steps=2)
    assert pred[:, observed == OCCUPIED].all() and not pred[:, observed == FREE].any()
    # a further segment scored per voxel (the CRPS), from the generator's own weights
    crps = tmp_path / "crps"
    summary = train(TrainConfig(**{**base, "steps": 6}, out=crps, condition=cond + ("noise",), loss="energy",
                                energy_distance="voxel", init_from=gen, checkpoint=tmp_path / "c.pt", lr=1e-3),
                    progress=False)
    assert summary["step"] == 6 and np.isfinite(summary["last_loss"])
    _, card = load_model(crps)
    assert card.training["loss"]["distance"] == "voxel" and "per voxel" in card.training["loss"]["kind"]
    assert Engine.from_dir(crps, device="cpu", threads=1).predict_cube(observed, n_samples=2, steps=2).shape[0] == 2
    # and one scored per 4-voxel patch
    patch = tmp_path / "patch"
    summary = train(TrainConfig(**{**base, "steps": 8}, out=patch, condition=cond + ("noise",), loss="energy",
                                energy_distance="patch", energy_patch=4, init_from=crps,
                                checkpoint=tmp_path / "p.pt", lr=1e-3), progress=False)
    assert summary["step"] == 8 and np.isfinite(summary["last_loss"])
    _, card = load_model(patch)
    assert card.training["loss"]["distance"] == "patch" and card.training["loss"]["patch_voxels"] == 4
    assert "per cubic patch" in card.training["loss"]["kind"]


def test_training_refuses_to_pool_datasets_of_different_truth(dataset: Path, tmp_path: Path) -> None:
    """A dataset written before the truth held surfaces only (no truth_version: 1) and one written after (2)
    teach different walls: pooling them is refused before any step, with both versions named."""
    import shutil

    newer = tmp_path / "newer"
    shutil.copytree(dataset, newer)
    manifest = json.loads((newer / "manifest.json").read_text())
    (newer / "manifest.json").write_text(json.dumps({**manifest, "truth_version": 2}))
    cfg = TrainConfig(data=dataset, extra_data=(newer,), out=tmp_path / "m", preset="tiny", steps=1, batch_size=2,
                      checkpoint=tmp_path / "ck.pt", eval_every=0)
    with pytest.raises(DataError, match=r"truth_version per dataset: .*: 1, .*: 2"):
        train(cfg, progress=False)
    assert not (tmp_path / "m").exists()
    out = tmp_path / "same"
    train(TrainConfig(data=newer, extra_data=(newer,), out=out, preset="tiny", steps=1, batch_size=2,
                      checkpoint=tmp_path / "ck2.pt", eval_every=0), progress=False)
    _, card = load_model(out)
    assert card.training["truth_version"] == 2
