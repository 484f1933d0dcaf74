"""Occupancy inpainting: observations kept exactly, per-row seeds, batch independence, no host syncs."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

torch = pytest.importorskip("torch")

from occdiff.model.devices import DeviceSettings, prepare_unet  # noqa: E402
from occdiff.model.sampler import inpaint_values, row_generators, row_seed, sample_inpainting  # noqa: E402
from occdiff.model.unet import build_unet, make_card  # noqa: E402
from occdiff.shared.cube import CubeGeometry  # noqa: E402
from occdiff.shared.errors import FieldValueError  # noqa: E402

GEO = CubeGeometry(shape=(5, 16, 16), voxel_size=0.1, z_below=0.3)
CPU = torch.device("cpu")
SETTINGS = DeviceSettings.for_device(CPU)
SAMPLERS = ("ddpm", "ddim", "dpmsolver")


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def unets() -> dict[str, object]:
    torch.manual_seed(0)
    return {mt: prepare_unet(build_unet("tiny", model_type=mt, geometry=GEO), SETTINGS)
            for mt in ("unconditional", "conditioned")}


def random_masks(n: int, seed: int, p_occ: float = 0.15, p_free: float = 0.35) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    r = torch.rand((n, *GEO.shape), generator=g)
    return r < p_occ, (r >= p_occ) & (r < p_occ + p_free)


def gens(*seeds: int) -> list[torch.Generator]:
    return [row_generators(s, 1, CPU)[0] for s in seeds]


def test_row_seeds_are_deterministic_and_distinct() -> None:
    assert row_seed(5, 0) == row_seed(5, 0)
    seeds = {row_seed(s, k) for s in range(20) for k in range(5)}
    assert len(seeds) == 100
    assert all(0 <= s < 2**64 for s in seeds)
    a, b = row_generators(3, 2, CPU)
    assert not torch.equal(torch.randn(4, generator=a), torch.randn(4, generator=b))


@pytest.mark.parametrize("sampler", SAMPLERS)
@pytest.mark.parametrize(("model_type", "prediction_type"),
                         [("unconditional", "epsilon"), ("unconditional", "v_prediction"), ("conditioned", "sample")])
def test_observed_voxels_kept_exactly(unets: dict, sampler: str, model_type: str, prediction_type: str) -> None:
    card = make_card("t", "tiny", model_type=model_type, prediction_type=prediction_type, geometry=GEO)
    occ, free = random_masks(3, seed=hash((sampler, model_type)) % 1000)
    out = sample_inpainting(unets[model_type], card, occ, free, gens(1, 2, 3), steps=4, sampler=sampler,
                            settings=SETTINGS)
    assert out.dtype == torch.bool and out.shape == occ.shape
    assert bool(out[occ].all()) and not bool(out[free].any())
    unknown = ~(occ | free)
    # the untrained model still predicts something in unknown space (not all one value)
    assert 0 < int(out[unknown].sum()) < int(unknown.sum())


def test_threshold_never_overrides_observations(unets: dict) -> None:
    occ, free = random_masks(1, seed=3)
    for threshold in (5.0, -5.0):
        card = make_card("t", "tiny", geometry=GEO, threshold=threshold)
        out = sample_inpainting(unets["unconditional"], card, occ, free, gens(0), steps=2, settings=SETTINGS)
        assert bool(out[occ].all()) and not bool(out[free].any())
        unknown = ~(occ | free)
        assert bool(out[unknown].all()) is (threshold < 0)


class Recorder:
    """Wraps a real denoiser and keeps its float outputs (the bool results hide tiny differences)."""

    def __init__(self, unet: object) -> None:
        self.unet, self.outputs, self.inputs = unet, [], []

    def __call__(self, x: torch.Tensor, t: torch.Tensor) -> object:
        out = self.unet(x, t)
        self.inputs.append(x.clone())
        self.outputs.append(out.sample.clone())
        return out


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_result_independent_of_batch_companions(unets: dict, sampler: str) -> None:
    """Same masks and seed alone, first in a batch, last in a bigger batch: identical bits at every step."""
    card = make_card("t", "tiny", geometry=GEO, prediction_type="v_prediction")
    occ, free = random_masks(5, seed=11)
    unet = unets["unconditional"]
    runs = []
    for rows, seeds, at in (([0], (42,), 0), ([0, 1, 2], (42, 7, 8), 0), ([4, 3, 2, 1, 0], (9, 8, 7, 6, 42), 4)):
        rec = Recorder(unet)
        out = sample_inpainting(rec, card, occ[rows], free[rows], gens(*seeds), steps=3, sampler=sampler,
                                settings=SETTINGS)
        runs.append((out[at], [o[at] for o in rec.outputs]))
    (alone, alone_steps), *others = runs
    for out, steps in others:
        assert torch.equal(out, alone)
        assert all(torch.equal(a, b) for a, b in zip(steps, alone_steps, strict=True))


def test_plain_unet_is_not_batch_invariant() -> None:
    """Why prepare_unet exists: without it, a row's U-Net output changes with the batch size on CPU."""
    torch.manual_seed(0)
    unet = build_unet("tiny", geometry=GEO).eval()
    x = torch.randn(3, *GEO.shape)
    with torch.inference_mode():
        alone, batched = unet(x[:1], 500).sample, unet(x, 500).sample[:1]
        assert not torch.equal(alone, batched)
        prepared = prepare_unet(unet, SETTINGS)
        assert torch.equal(prepared(x[:1], 500).sample, prepared(x, 500).sample[:1])


def test_same_seed_same_result_other_seed_other_result(unets: dict) -> None:
    card = make_card("t", "tiny", geometry=GEO)
    occ, free = random_masks(1, seed=5)
    unet = unets["unconditional"]
    a = sample_inpainting(unet, card, occ, free, gens(1), steps=3, settings=SETTINGS)
    b = sample_inpainting(unet, card, occ, free, gens(1), steps=3, settings=SETTINGS)
    c = sample_inpainting(unet, card, occ, free, gens(2), steps=3, settings=SETTINGS)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


class RecordingUNet:
    """A fake denoiser that predicts zero and records what it was fed (a pure-core test of the loop)."""

    def __init__(self) -> None:
        self.inputs: list[torch.Tensor] = []
        self.timesteps: list[int] = []

    def __call__(self, x: torch.Tensor, t: torch.Tensor) -> SimpleNamespace:
        self.inputs.append(x.clone())
        self.timesteps.append(int(t))
        return SimpleNamespace(sample=torch.zeros(x.shape[0], GEO.nz, GEO.nx, GEO.ny))


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_observations_noised_to_the_current_level(sampler: str) -> None:
    card = make_card("t", "tiny", geometry=GEO, model_type="conditioned")
    occ, free = random_masks(2, seed=8)
    fake = RecordingUNet()
    sample_inpainting(fake, card, occ, free, gens(1, 2), steps=10, sampler=sampler)
    assert len(fake.inputs) == 10
    assert fake.timesteps == sorted(fake.timesteps, reverse=True) and fake.timesteps[-1] <= 100
    first, last = fake.inputs[0], fake.inputs[-1]
    assert first.shape == (2, 3 * GEO.nz, GEO.nx, GEO.ny)
    # conditioned input: [x_t, occupied, free]
    assert torch.equal(last[:, GEO.nz:2 * GEO.nz], occ.float()) and torch.equal(last[:, 2 * GEO.nz:], free.float())
    x_first, x_last = first[:, :GEO.nz], last[:, :GEO.nz]
    # near t = 1000 the observed voxels are almost pure noise; near t = 0 almost their clean values
    assert abs(float(x_first[occ].mean())) < 0.2 and 0.8 < float(x_first[occ].std()) < 1.2
    abar = make_scheduler_abar(card, fake.timesteps[-1])
    assert torch.allclose(x_last[occ].mean(), torch.tensor(abar ** 0.5), atol=0.05)
    assert torch.allclose(x_last[free].mean(), torch.tensor(-(abar ** 0.5)), atol=0.05)
    assert float(x_last[occ].std()) == pytest.approx((1 - abar) ** 0.5, rel=0.2)


def make_scheduler_abar(card: object, t: int) -> float:
    from occdiff.model.unet import make_scheduler

    return float(make_scheduler("ddpm", card).alphas_cumprod[t])


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_no_item_calls_in_the_loop(unets: dict, sampler: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """.item() forces a host-device sync on a GPU; the loop (and the schedulers it drives) never call it.

    (DDPMScheduler.previous_timestep does call nonzero(), on its host-side timestep table: no device sync.)"""
    def forbidden(self: torch.Tensor) -> None:
        raise AssertionError("Tensor.item() called inside the sampler")

    card = make_card("t", "tiny", geometry=GEO)
    occ, free = random_masks(2, seed=1)
    monkeypatch.setattr(torch.Tensor, "item", forbidden)
    out = sample_inpainting(unets["unconditional"], card, occ, free, gens(1, 2), steps=3, sampler=sampler,
                            settings=SETTINGS)
    monkeypatch.undo()
    assert out.shape == occ.shape


def test_argument_errors(unets: dict) -> None:
    card = make_card("t", "tiny", geometry=GEO, max_steps=50)
    occ, free = random_masks(2, seed=1)
    unet = unets["unconditional"]
    with pytest.raises(FieldValueError, match="generators"):
        sample_inpainting(unet, card, occ, free, gens(1), steps=3)
    with pytest.raises(FieldValueError, match="steps"):
        sample_inpainting(unet, card, occ, free, gens(1, 2), steps=51)
    with pytest.raises(FieldValueError, match="sampler"):
        sample_inpainting(unet, card, occ, free, gens(1, 2), steps=3, sampler="euler")
    with pytest.raises(FieldValueError, match="must both be"):
        sample_inpainting(unet, card, occ[0], free[0], gens(1), steps=3)


def test_bf16_cpu_precision_is_batch_invariant_and_keeps_observations(requires_cpu_bf16: None) -> None:
    torch.manual_seed(0)
    source = build_unet("tiny", geometry=GEO)
    settings = DeviceSettings.for_device(CPU, precision="bf16")
    assert settings.dtype == torch.bfloat16 and settings.channels_last and settings.autocast_dtype is None
    unet = prepare_unet(source, settings)
    assert next(source.parameters()).dtype == torch.float32  # the caller's weights are not cast
    card = make_card("t", "tiny", geometry=GEO)
    occ, free = random_masks(3, seed=4)
    outs = []
    for rows, seeds, at in (([0], (5,), 0), ([1, 2, 0], (6, 7, 5), 2)):
        rec = Recorder(unet)
        out = sample_inpainting(rec, card, occ[rows], free[rows], gens(*seeds), steps=3, settings=settings)
        assert rec.outputs[0].dtype == torch.bfloat16
        outs.append((out[at], [o[at] for o in rec.outputs]))
    assert torch.equal(outs[0][0], outs[1][0])
    assert all(torch.equal(a, b) for a, b in zip(outs[0][1], outs[1][1], strict=True))
    assert bool(outs[0][0][occ[0]].all()) and not bool(outs[0][0][free[0]].any())


@pytest.mark.slow
def test_prior_skip_adds_the_geometric_prior_to_the_output() -> None:
    """A U-Net whose output is zero, with prior_skip, predicts exactly the geometric prior in unknown space."""
    from occdiff.model.prior import geometric_prior
    from occdiff.model.unet import condition_channels, prior_skip_term

    blocks = ("observed_occupied", "observed_free", "geometric_prior")
    geo = CubeGeometry(shape=(12, 16, 16), voxel_size=0.1, z_below=0.3)
    torch.manual_seed(0)
    unet = build_unet("tiny", model_type="conditioned", geometry=geo, condition=blocks)
    with torch.no_grad():
        unet.conv_out.weight.zero_()
        unet.conv_out.bias.zero_()
    # a floor at layer 2 seen in the middle of the cube, a wall column seen high up: the prior grows both
    occ = torch.zeros((2, *geo.shape), dtype=torch.bool)
    free = torch.zeros_like(occ)
    occ[:, 2, 4:12, 4:12] = True
    free[:, 3:, 4:12, 4:12] = True
    occ[1, 3:10, 14, 8] = True
    free[1, 3:10, 14, 8] = False
    prior = geometric_prior(occ, free)
    assert (prior & ~(occ | free)).any()
    cond = condition_channels(occ, free, "conditioned", blocks)
    term = prior_skip_term(cond, "conditioned", blocks, 0.5)
    assert torch.equal(term, torch.where(prior, 0.5, -0.5))
    assert prior_skip_term(cond, "conditioned", blocks, 0.0) is None
    card = make_card("t", "tiny", model_type="conditioned", prediction_type="sample", geometry=geo,
                     condition=blocks, prior_skip=0.5, threshold=0.0,
                     scheduler={**make_card("t", "tiny").scheduler, "timestep_spacing": "trailing"})
    out = sample_inpainting(unet, card, occ, free, gens(1, 2), steps=1, sampler="ddim", settings=SETTINGS)
    assert torch.equal(out, prior)
    # without the skip the same zero output predicts nothing beyond the observations
    plain = make_card("t", "tiny", model_type="conditioned", prediction_type="sample", geometry=geo,
                      condition=blocks, threshold=0.0)
    assert torch.equal(sample_inpainting(unet, plain, occ, free, gens(1, 2), steps=1, sampler="ddim",
                                         settings=SETTINGS), occ)


class RandomOutUNet:
    """Records its input and answers a fixed random output (a stand-in denoiser of any prediction type)."""

    def __init__(self) -> None:
        self.inputs: list[torch.Tensor] = []
        self.outputs: list[torch.Tensor] = []

    def __call__(self, x: torch.Tensor, t: torch.Tensor) -> SimpleNamespace:
        self.inputs.append(x.clone())
        out = torch.randn((x.shape[0], GEO.nz, GEO.nx, GEO.ny), generator=torch.Generator().manual_seed(len(self.inputs)))
        self.outputs.append(out)
        return SimpleNamespace(sample=out)


@pytest.mark.parametrize("prediction_type", ["epsilon", "v_prediction", "sample"])
def test_on_x0_is_the_schedulers_clean_estimate_with_observations_pasted(prediction_type: str) -> None:
    from occdiff.model.unet import make_scheduler

    base = make_card("t", "tiny", geometry=GEO, prediction_type=prediction_type)
    card = make_card("t", "tiny", geometry=GEO, prediction_type=prediction_type,
                     scheduler={**base.scheduler, "clip_sample": False, "timestep_spacing": "trailing"})
    occ, free = random_masks(2, seed=3)
    fake = RandomOutUNet()
    seen: list[tuple[int, torch.Tensor]] = []
    sample_inpainting(fake, card, occ, free, gens(1, 2), steps=3, sampler="ddim",
                      on_x0=lambda i, x0: seen.append((i, x0.clone())))
    assert [i for i, _ in seen] == [0, 1, 2]
    sched = make_scheduler("ddim", card)
    sched.set_timesteps(3)
    assert int(sched.timesteps[0]) == 999  # trailing spacing: the first step is the highest noise level
    for (i, x0), x_in, out in zip(seen, fake.inputs, fake.outputs, strict=True):
        ref = sched.step(out, sched.timesteps[i], x_in, return_dict=True).pred_original_sample
        unknown = ~(occ | free)
        assert torch.allclose(x0[unknown], ref[unknown], rtol=1e-4, atol=1e-4)
        assert torch.equal(x0[occ], torch.ones_like(x0[occ])) and torch.equal(x0[free], -torch.ones_like(x0[free]))


def test_on_x0_does_not_change_the_result(unets: dict) -> None:
    card = make_card("t", "tiny", geometry=GEO)
    occ, free = random_masks(2, seed=4)
    plain = sample_inpainting(unets["unconditional"], card, occ, free, gens(5, 6), steps=2)
    hooked = sample_inpainting(unets["unconditional"], card, occ, free, gens(5, 6), steps=2, on_x0=lambda i, x: None)
    assert torch.equal(plain, hooked)


def test_a_noise_block_makes_draws_differ_and_stays_seeded_and_batch_invariant() -> None:
    """A generator model (a last 'noise' input block): its input noise comes from each row's own
    generator, so a seed still fixes the result, companions still do not change it, and two seeds give
    two different clean estimates of the same observation."""
    cond = ("observed_occupied", "observed_free", "noise")
    torch.manual_seed(0)
    unet = prepare_unet(build_unet("tiny", model_type="conditioned", geometry=GEO, condition=cond), SETTINGS)
    card = make_card("t", "tiny", model_type="conditioned", prediction_type="sample", geometry=GEO, condition=cond)
    occ, free = random_masks(3, seed=4)
    rec = Recorder(unet)
    alone = inpaint_values(rec, card, occ[:1], free[:1], gens(5), steps=3, settings=SETTINGS)
    fed = rec.inputs[0][0]
    assert fed.shape[0] == GEO.nz * 4  # x_t, two masks, then the noise block
    noise_block = fed[3 * GEO.nz:]
    assert abs(float(noise_block.mean())) < 0.2 and 0.8 < float(noise_block.std()) < 1.2
    batched = inpaint_values(unet, card, occ[[0, 0, 1]], free[[0, 0, 1]], gens(5, 6, 7), steps=3, settings=SETTINGS)
    assert torch.equal(batched[0], alone[0])
    unobserved = ~(occ[0] | free[0])
    assert not torch.equal(batched[0][unobserved], batched[1][unobserved])  # same cube, other draw


def test_the_noise_block_must_come_last() -> None:
    from occdiff.shared.errors import ModelError

    for bad in (("noise", "observed_occupied"), ("noise",)):
        with pytest.raises(ModelError, match="'noise' block comes last"):
            build_unet("tiny", model_type="conditioned", geometry=GEO, condition=bad)
