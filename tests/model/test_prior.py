"""The torch geometric prior: the same completion as the eval baseline, batched, and as a model input."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from occdiff.eval.baselines import GeoParams, geometric_completion  # noqa: E402
from occdiff.model.prior import PriorParams, geometric_prior  # noqa: E402
from occdiff.model.unet import (  # noqa: E402
    build_unet,
    condition_channels,
    in_channels_for,
    make_card,
    model_input,
)
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN, CubeGeometry  # noqa: E402
from occdiff.shared.errors import ModelError  # noqa: E402

GEO = CubeGeometry(shape=(23, 32, 32), voxel_size=0.1, z_below=1.3)


def _scene(rng: np.random.Generator) -> np.ndarray:
    """A corridor seen from one side: floor, a wall, a box, a ceiling; x >= cut unknown, plus dropouts."""
    nz, nx, ny = GEO.shape
    zf = int(rng.integers(1, 5))
    truth = np.full(GEO.shape, FREE, np.uint8)
    truth[zf] = OCCUPIED
    truth[zf + 20 if zf + 20 < nz else nz - 1] = OCCUPIED
    wy = int(rng.integers(4, 28))
    truth[zf:, :, wy] = OCCUPIED
    truth[zf + 1:zf + 5, 5:9, 5:9] = OCCUPIED
    obs = truth.copy()
    obs[:, int(rng.integers(8, 24)):, :] = UNKNOWN
    obs[rng.random(GEO.shape) < 0.2] = UNKNOWN
    return obs


@pytest.mark.parametrize("ceiling", [False, True])
def test_prior_equals_the_eval_geometric_completion(ceiling: bool) -> None:
    rng = np.random.default_rng(3)
    obs = np.stack([_scene(rng) for _ in range(6)])
    p = PriorParams(ceiling=ceiling)
    g = GeoParams(floor_min_cells=p.min_cells, floor_grow=p.grow, floor_thickness=p.floor_thickness,
                  floor_through_walls=False, ceiling=ceiling, wall_min_voxels=p.wall_min_voxels,
                  wall_min_top=p.wall_min_top, wall_min_share=p.wall_min_share, wall_extend=0, wall_thicken=0)
    ref = geometric_completion(obs, g)
    got = geometric_prior(torch.from_numpy(obs == OCCUPIED), torch.from_numpy(obs == FREE), p).numpy()
    assert ref.sum() > (obs == OCCUPIED).sum()  # the scene gives the rule something to complete
    assert np.array_equal(got, ref)
    # observations persist
    assert got[obs == OCCUPIED].all() and not got[obs == FREE].any()


@pytest.mark.slow
def test_geometric_prior_condition_is_a_model_input() -> None:
    cond = ("observed_occupied", "observed_free", "geometric_prior")
    assert in_channels_for("conditioned", 23, cond) == 92
    unet = build_unet("tiny", model_type="conditioned", geometry=GEO, condition=cond)
    rng = np.random.default_rng(0)
    obs = np.stack([_scene(rng) for _ in range(2)])
    occ, free = torch.from_numpy(obs == OCCUPIED), torch.from_numpy(obs == FREE)
    c = condition_channels(occ, free, "conditioned", cond)
    assert c.shape == (2, 69, 32, 32) and c.dtype == torch.float32
    assert torch.equal(c[:, 46:] > 0.5, geometric_prior(occ, free))
    x = torch.zeros(2, 23, 32, 32)
    inp = model_input(x, occ.float(), free.float(), "conditioned", condition=cond)
    assert torch.equal(inp, model_input(x, occ, free, "conditioned", cond=c))
    assert unet(inp, torch.tensor([5, 5])).sample.shape == (2, 23, 32, 32)
    card = make_card("p", "tiny", model_type="conditioned", geometry=GEO, condition=cond)
    assert card.to_dict()["condition"] == list(cond)
    with pytest.raises(ModelError, match="condition"):
        make_card("p", "tiny", model_type="conditioned", geometry=GEO, condition=("depth",))
    with pytest.raises(ModelError, match="unconditional"):
        make_card("p", "tiny", model_type="unconditional", geometry=GEO, condition=cond)


@pytest.mark.slow
def test_prior_identity_init_reproduces_the_prior_whatever_the_noise() -> None:
    from occdiff.train.trainer import prior_identity_init

    cond = ("observed_occupied", "observed_free", "geometric_prior")
    unet = build_unet("cpu", model_type="conditioned", geometry=GEO, condition=cond)
    prior_identity_init(unet, GEO.nz, cond)
    rng = np.random.default_rng(5)
    obs = np.stack([_scene(rng) for _ in range(3)])
    occ, free = torch.from_numpy(obs == OCCUPIED), torch.from_numpy(obs == FREE)
    c = condition_channels(occ, free, "conditioned", cond)
    with torch.no_grad():
        for t in (999, 500, 3):
            x = torch.randn(3, *GEO.shape)
            out = unet(model_input(x, occ, free, "conditioned", cond=c), torch.tensor([t] * 3)).sample
            assert torch.equal(out > 0, geometric_prior(occ, free))
    with pytest.raises(ModelError, match="geometric_prior"):
        prior_identity_init(unet, GEO.nz, ("observed_occupied", "observed_free"))
    with pytest.raises(ModelError, match="norm_num_groups"):
        prior_identity_init(build_unet("tiny", model_type="conditioned", geometry=GEO, condition=cond), GEO.nz, cond)
