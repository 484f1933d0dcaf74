"""The U-Net presets, the model card and the model directory (save, load offline, precise errors)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest

torch = pytest.importorskip("torch")

from occdiff.model.unet import (  # noqa: E402
    CARD_FILE,
    WEIGHTS_FILE,
    ModelCard,
    build_unet,
    count_parameters,
    encode_occupancy,
    load_model,
    make_card,
    make_scheduler,
    model_input,
    save_model,
)
from occdiff.shared.cube import CubeGeometry  # noqa: E402
from occdiff.shared.errors import FieldValueError, GeometryError, ModelError  # noqa: E402

SMALL = CubeGeometry(shape=(5, 16, 16), voxel_size=0.1, z_below=0.3)


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


@pytest.mark.parametrize(("nz", "expected"), [(23, 101_167_895), (13, 101_144_845)])
def test_paper_preset_parameter_count(nz: int, expected: int) -> None:
    geo = CubeGeometry(shape=(nz, 64, 64), voxel_size=0.1, z_below=min(1.3, nz * 0.1))
    with torch.device("meta"):  # no memory, no init time: only the shapes matter here
        unet = build_unet("paper", geometry=geo)
    assert count_parameters(unet) == expected


def test_conditioned_has_three_times_the_input_channels() -> None:
    unet = build_unet("tiny", model_type="conditioned", geometry=SMALL)
    assert unet.config.in_channels == 15 and unet.config.out_channels == 5
    x = torch.zeros(2, 5, 16, 16)
    occ = torch.ones(2, 5, 16, 16, dtype=torch.bool)
    inp = model_input(x, occ, ~occ, "conditioned")
    assert inp.shape == (2, 15, 16, 16)
    assert torch.equal(inp[:, 5:10], torch.ones(2, 5, 16, 16)) and torch.equal(inp[:, 10:], torch.zeros(2, 5, 16, 16))
    assert model_input(x, occ, ~occ, "unconditional") is x
    out = unet(inp, torch.tensor([3, 3])).sample
    assert out.shape == (2, 5, 16, 16)


def test_build_errors() -> None:
    with pytest.raises(ModelError, match="unknown preset"):
        build_unet("huge")
    with pytest.raises(ModelError, match="model_type"):
        build_unet("tiny", model_type="cross-attention", geometry=SMALL)
    with pytest.raises(GeometryError, match="multiples of 8"):
        build_unet("tiny", geometry=CubeGeometry(shape=(5, 20, 16), voxel_size=0.1, z_below=0.2))
    with pytest.raises(ModelError, match="norm_num_groups"):
        build_unet("tiny", geometry=SMALL, norm_num_groups=3)


def test_value_encoding() -> None:
    occ = torch.tensor([True, False])
    assert encode_occupancy(occ).tolist() == [1.0, -1.0]


def test_card_validation() -> None:
    card = make_card("m", "tiny", geometry=SMALL)
    assert ModelCard.from_dict(json.loads(json.dumps(card.to_dict()))) == card
    with pytest.raises(ModelError, match="prediction_type") as exc:
        make_card("m", "tiny", prediction_type="x0")
    assert exc.value.field == "prediction_type"
    with pytest.raises(ModelError, match="default_steps"):
        make_card("m", "tiny", default_steps=2000)
    with pytest.raises(ModelError, match="unknown field"):
        ModelCard.from_dict({**card.to_dict(), "colour": "red"})
    with pytest.raises(ModelError, match="model_id"):
        ModelCard.from_dict({**card.to_dict(), "model_id": ""})
    with pytest.raises(ModelError, match="geometry"):
        ModelCard.from_dict({**card.to_dict(), "geometry": {"shape": [0, 1, 1]}})
    with pytest.raises(ModelError, match="prior_skip needs") as exc:
        make_card("m", "tiny", prediction_type="sample", model_type="conditioned", prior_skip=0.5)  # no prior block
    assert exc.value.field == "prior_skip"
    with pytest.raises(ModelError, match="prior_skip must be"):
        make_card("m", "tiny", prior_skip=float("nan"))
    ok = make_card("m", "tiny", prediction_type="sample", model_type="conditioned", prior_skip=0.5,
                   condition=("observed_occupied", "observed_free", "geometric_prior"))
    assert ModelCard.from_dict(json.loads(json.dumps(ok.to_dict()))).prior_skip == 0.5


@pytest.mark.parametrize("prediction_type", ["epsilon", "v_prediction", "sample"])
@pytest.mark.parametrize("sampler", ["ddpm", "ddim", "dpmsolver"])
def test_make_scheduler(sampler: str, prediction_type: str) -> None:
    card = make_card("m", "tiny", prediction_type=prediction_type)
    a, b = make_scheduler(sampler, card), make_scheduler(sampler, card)
    assert a is not b  # fresh per batch
    assert a.config.prediction_type == prediction_type
    assert a.config.num_train_timesteps == 1000
    a.set_timesteps(30)
    assert len(a.timesteps) == 30
    if sampler == "dpmsolver":
        assert a.config.algorithm_type == "dpmsolver++"


def test_make_scheduler_rejects_unknown_or_disallowed_sampler() -> None:
    with pytest.raises(FieldValueError) as exc:
        make_scheduler("euler", make_card("m", "tiny"))
    assert exc.value.field == "sampler"
    with pytest.raises(FieldValueError, match="does not allow"):
        make_scheduler("ddim", make_card("m", "tiny", samplers=("ddpm",)))


def _saved(tmp_path: Path, model_type: str = "unconditional") -> tuple[Path, object, ModelCard]:
    torch.manual_seed(0)
    unet = build_unet("tiny", model_type=model_type, geometry=SMALL)
    card = make_card("tiny-test", "tiny", model_type=model_type, prediction_type="v_prediction", geometry=SMALL,
                     training={"command": "test", "steps": 0}, metrics={"iou": 0.5})
    return save_model(tmp_path / "m", unet, card), unet, card


@pytest.mark.parametrize("model_type", ["unconditional", "conditioned"])
def test_save_load_roundtrip(tmp_path: Path, model_type: str) -> None:
    path, unet, card = _saved(tmp_path, model_type)
    assert sorted(p.name for p in path.iterdir()) == sorted(["config.json", WEIGHTS_FILE, CARD_FILE])
    loaded, card2 = load_model(path)
    assert card2 == card
    assert not loaded.training
    sd1, sd2 = unet.state_dict(), loaded.state_dict()
    assert sd1.keys() == sd2.keys()
    assert all(torch.equal(sd1[k], sd2[k]) for k in sd1)
    x = torch.randn(1, loaded.config.in_channels, 16, 16)
    with torch.inference_mode():
        # The weights are bitwise equal (above); the outputs are compared with a tolerance because the
        # same weights in other buffers need not give the same bits on every CPU: oneDNN's AVX2 kernels
        # pick their blocking by buffer alignment (bitwise equal on AVX-512 machines, not on AVX2 ones).
        torch.testing.assert_close(unet.eval()(x, 5).sample, loaded(x, 5).sample, rtol=1e-5, atol=1e-5)


def test_load_with_dtype(tmp_path: Path) -> None:
    path, _, _ = _saved(tmp_path)
    loaded, _ = load_model(path, dtype=torch.bfloat16)
    assert next(loaded.parameters()).dtype == torch.bfloat16


def test_load_missing_dir(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match="does not exist"):
        load_model(tmp_path / "nope")


def _card_of_another_geometry(path: Path, card: ModelCard) -> None:
    other = CubeGeometry(shape=(7, 16, 16), voxel_size=0.1, z_below=0.3)
    (path / CARD_FILE).write_text(json.dumps({**card.to_dict(), "geometry": other.to_dict()}))


@pytest.mark.parametrize(("damage", "match"), [
    (lambda path, card: (path / CARD_FILE).unlink(), "no model card"),
    (lambda path, card: (path / CARD_FILE).write_text("{not json"), "not readable JSON"),
    (lambda path, card: (path / WEIGHTS_FILE).unlink(), "safetensors"),
    (_card_of_another_geometry, "channels"),
], ids=["missing_card", "bad_card_json", "missing_weights", "card_geometry_mismatch"])
def test_load_refuses_a_damaged_model_dir(tmp_path: Path, damage: Callable[[Path, ModelCard], object],
                                          match: str) -> None:
    path, _, card = _saved(tmp_path)
    damage(path, card)
    with pytest.raises(ModelError, match=match):
        load_model(path)


def test_load_weights_shape_mismatch(tmp_path: Path) -> None:
    """Weights from another network under a config that promises this one."""
    path, _, _ = _saved(tmp_path)
    other = save_model(tmp_path / "other", build_unet("tiny", geometry=SMALL, block_out_channels=(16, 16, 16, 16)),
                       make_card("o", "tiny", geometry=SMALL))
    (path / WEIGHTS_FILE).write_bytes((other / WEIGHTS_FILE).read_bytes())
    with pytest.raises(ModelError, match="cannot load"):
        load_model(path)


def test_save_rejects_card_mismatch(tmp_path: Path) -> None:
    unet = build_unet("tiny", geometry=SMALL)
    with pytest.raises(ModelError, match="channels"):
        save_model(tmp_path / "m", unet, make_card("m", "tiny", model_type="conditioned", geometry=SMALL))


def test_card_training_ranges_are_read_and_checked():
    from pathlib import Path

    from occdiff.model.unet import ModelCard, make_card, read_card
    from occdiff.shared.errors import ModelError
    from occdiff.sim.dataset import DatasetParams

    models = Path(__file__).resolve().parents[2] / "models"
    # v1 was trained on cubes of the generator's default sensor heights; v2 (MSE) and the default on 0.3-1.6 m
    assert read_card(models / "occdiff-cpu-v1").training_ranges == {"sensor_height_m": list(DatasetParams().sensor_height)}
    mse = read_card(models / "occdiff-cpu-mse")
    assert mse.training_ranges["sensor_height_m"] == [0.3, 1.6] and mse.default_steps == 4
    shipped = read_card(models / "occdiff-cpu")
    assert shipped.training_ranges["sensor_height_m"] == [0.3, 1.6] and shipped.default_steps == 2
    card = make_card("t", "tiny", training_ranges={"sensor_height_m": (0.4, 0.6)})
    assert ModelCard.from_dict(card.to_dict()).training_ranges == {"sensor_height_m": [0.4, 0.6]}
    for bad in ({"sensor_height_m": [1.1, 0.9]}, {"sensor_height_m": [0.9]}, {"sensor_height_m": "1 m"}):
        with pytest.raises(ModelError) as exc:
            make_card("t", "tiny", training_ranges=bad)
        assert exc.value.field == "training_ranges"


@pytest.mark.slow
def test_the_default_model_is_a_generator_whose_samples_differ():
    """The default models/occdiff-cpu (trained with the energy score), served by the real engine: its card takes a noise block, two samples of a
    half-observed cube keep every observation and differ where nothing was observed."""
    from pathlib import Path

    import numpy as np

    from occdiff.model.unet import default_model_dir
    from occdiff.server.engine import Engine
    from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN

    assert default_model_dir() == Path(__file__).resolve().parents[2] / "models" / "occdiff-cpu"
    engine = Engine.from_dir(default_model_dir(), device="cpu", threads=1)
    assert engine.card.condition[-1] == "noise" and engine.card.training["loss"]["kind"].startswith("energy")
    nz, nx, ny = engine.geometry.shape
    floor = round((engine.geometry.z_below - 1.0) / engine.geometry.voxel_size)  # a sensor 1 m above it
    cube = np.full((nz, nx, ny), FREE, dtype=np.uint8)
    cube[:floor] = UNKNOWN
    cube[floor] = OCCUPIED
    cube[:, 40, :] = OCCUPIED  # a wall
    cube[:, :, 32:] = UNKNOWN  # the far half unseen
    pred = engine.predict_cube(cube, n_samples=2, steps=2, seed=3)
    assert pred[:, cube == OCCUPIED].all() and not pred[:, cube == FREE].any()
    unseen = cube == UNKNOWN
    assert (pred[0][unseen] != pred[1][unseen]).mean() > 0.001


@pytest.mark.slow
def test_the_shipped_per_voxel_probe_is_served_and_its_samples_differ():
    """models/occdiff-cpu-crps, trained with the per-voxel energy score, loads in the real engine with its
    card's loss and calibration, keeps observations and spreads where nothing was observed."""
    from pathlib import Path

    import numpy as np

    from occdiff.server.engine import Engine
    from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN

    path = Path(__file__).resolve().parents[2] / "models" / "occdiff-cpu-crps"
    engine = Engine.from_dir(path, device="cpu", threads=1)
    assert engine.card.training["loss"]["distance"] == "voxel" and engine.card.calibration["probability"]
    nz, nx, ny = engine.geometry.shape
    cube = np.full((nz, nx, ny), UNKNOWN, dtype=np.uint8)
    cube[:, : nx // 2] = FREE
    cube[:, : nx // 2, 0] = OCCUPIED  # a wall along one side of the seen half
    samples = engine.predict_cube(cube, n_samples=5, steps=2, seed=3)
    assert samples[:, cube == OCCUPIED].all() and not samples[:, cube == FREE].any()
    unseen = samples[:, cube == UNKNOWN]
    votes = unseen.sum(axis=0)
    assert np.count_nonzero((votes > 0) & (votes < 5)) > 0.01 * unseen.shape[1]
