"""The engine: batching across jobs, per-job results independent of grouping, a real model dir loaded offline."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from occdiff.model.devices import configure_threads, describe_machine, select_device  # noqa: E402
from occdiff.model.unet import build_unet, make_card, save_model  # noqa: E402
from occdiff.server.engine import Engine  # noqa: E402
from occdiff.server.jobs import EngineProtocol, Job  # noqa: E402
from occdiff.shared.cube import FREE, OCCUPIED, UNKNOWN, CubeGeometry  # noqa: E402
from occdiff.shared.errors import (  # noqa: E402
    ConflictingVoxels,
    FieldValueError,
    GeometryError,
    ModelError,
    OccdiffError,
    ShapeMismatch,
)

GEO = CubeGeometry(shape=(5, 16, 16), voxel_size=0.1, z_below=0.3)


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    unet = build_unet("tiny", geometry=GEO)
    card = make_card("tiny-engine", "tiny", prediction_type="v_prediction", geometry=GEO, default_steps=3,
                     max_steps=20)
    return save_model(tmp_path_factory.mktemp("models") / "tiny", unet, card)


@pytest.fixture(scope="module")
def engine(model_dir: Path) -> Engine:
    return Engine.from_dir(model_dir, device="cpu", threads=1, max_batch_samples=3)


def job(seed: int, n: int = 1, *, steps: int = 3, sampler: str = "ddpm") -> Job:
    rng = np.random.default_rng(seed)
    r = rng.random(GEO.shape)
    return Job(occupied=r < 0.15, free=(r >= 0.15) & (r < 0.5), n_samples=n, steps=steps, sampler=sampler, seed=seed)


def test_engine_implements_the_protocol(engine: Engine) -> None:
    proto_attrs = [a for a in EngineProtocol.__annotations__]
    assert all(hasattr(engine, a) for a in proto_attrs)
    assert engine.model_id == "tiny-engine" and engine.geometry == GEO
    assert engine.default_steps == 3 and engine.max_steps == 20
    assert engine.samplers == ("ddpm", "ddim", "dpmsolver") and engine.max_batch_samples == 3
    assert engine.device.type == "cpu" and engine.threads == 1


def test_run_shapes_and_observations(engine: Engine) -> None:
    jobs = [job(1, 2), job(2, 1)]
    out = engine.run(jobs)
    assert [o.shape for o in out] == [(2, *GEO.shape), (1, *GEO.shape)]
    for j, o in zip(jobs, out, strict=True):
        assert o.dtype == np.bool_
        assert o[:, j.occupied].all() and not o[:, j.free].any()
    # the samples of one job use different seeds, so they differ in unknown space
    assert not np.array_equal(out[0][0], out[0][1])


@pytest.mark.parametrize("sampler", ["ddpm", "dpmsolver"])
def test_result_independent_of_grouping(engine: Engine, sampler: str) -> None:
    """A job alone, or among others and split over chunks of max_batch_samples=3: identical bits."""
    target = job(7, 2, sampler=sampler)
    alone = engine.run([target])[0]
    grouped = engine.run([job(3, 2, sampler=sampler), target, job(4, 3, sampler=sampler)])[1]  # rows 2-3 span chunks
    assert np.array_equal(alone, grouped)


def test_predict_cube(engine: Engine) -> None:
    cube = np.full(GEO.shape, UNKNOWN, dtype=np.uint8)
    cube[0] = FREE
    cube[1, :4] = OCCUPIED
    out = engine.predict_cube(cube, n_samples=2, seed=5, sampler="ddim", progress=True)
    assert out.shape == (2, *GEO.shape)
    assert out[:, 1, :4].all() and not out[:, 0].any()
    again = engine.predict_cube(cube, n_samples=2, seed=5, sampler="ddim")
    assert np.array_equal(out, again)
    with pytest.raises(ShapeMismatch):
        engine.predict_cube(np.zeros((5, 8, 8), dtype=np.uint8))
    with pytest.raises(GeometryError):
        engine.predict_cube(np.full(GEO.shape, 3, dtype=np.uint8))


def test_run_errors(engine: Engine) -> None:
    with pytest.raises(FieldValueError, match="share steps"):
        engine.run([job(1, steps=3), job(2, steps=4)])
    with pytest.raises(FieldValueError, match="steps"):
        engine.run([job(1, steps=21)])
    with pytest.raises(FieldValueError, match="sampler"):
        engine.run([job(1, sampler="euler")])
    with pytest.raises(FieldValueError, match="at least one"):
        engine.run([])
    bad = Job(occupied=np.zeros((5, 8, 8), bool), free=np.zeros((5, 8, 8), bool), n_samples=1, steps=3,
              sampler="ddpm", seed=0)
    with pytest.raises(ShapeMismatch):
        engine.run([bad])
    both = np.zeros(GEO.shape, bool)
    both[0, 0, 0] = True
    with pytest.raises(ConflictingVoxels):
        engine.run([Job(occupied=both, free=both, n_samples=1, steps=3, sampler="ddpm", seed=0)])


def test_warmup_runs_one_blank_batch_per_size(engine: Engine, monkeypatch: pytest.MonkeyPatch) -> None:
    real, seen = engine.run, []

    def run(jobs, **kw):
        out = real(jobs, **kw)
        seen.append([(j.n_samples, j.steps, j.sampler, bool(j.occupied.any() or j.free.any())) for j in jobs])
        assert [o.shape for o in out] == [(j.n_samples, *GEO.shape) for j in jobs]
        return out

    monkeypatch.setattr(engine, "run", run)
    engine.warmup(steps=1)  # default sizes: 1 and max_batch_samples (3), one empty job each
    assert seen == [[(1, 1, "ddpm", False)], [(3, 1, "ddpm", False)]]
    seen.clear()
    engine.warmup(steps=50, batch_sizes=(2,))  # steps capped at the card's max_steps (20)
    assert seen == [[(2, 20, "ddpm", False)]]


def test_from_dir_offline_and_missing(model_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    eng = Engine.from_dir(model_dir, device="auto", threads=1)
    assert eng.device.type in ("cpu", "cuda")
    assert eng.run([job(1)])[0].shape == (1, *GEO.shape)
    with pytest.raises(ModelError, match="does not exist"):
        Engine.from_dir(tmp_path / "missing")


def test_engine_from_a_live_unet_keeps_training_semantics() -> None:
    """An engine built on a model still being trained must not change what training computes."""
    torch.set_num_threads(1)
    torch.manual_seed(0)
    unet = build_unet("tiny", geometry=GEO).eval()  # (the engine puts it in eval mode)
    x, t = torch.randn(3, *GEO.shape), torch.tensor([10, 500, 900])
    before = unet(x, t).sample.detach()
    Engine(unet, make_card("live", "tiny", geometry=GEO), device="cpu", threads=1)
    after = unet(x, t).sample.detach()  # grad enabled: the hooks step aside
    assert torch.equal(before, after)


def test_device_helpers() -> None:
    assert select_device("cpu").type == "cpu"
    if not torch.cuda.is_available():
        with pytest.raises(OccdiffError, match="CUDA is not available"):
            select_device("cuda")
    with pytest.raises(OccdiffError, match="only cpu and cuda"):
        select_device("meta")
    with pytest.raises(OccdiffError, match="unknown device"):
        select_device("gpu0")
    with pytest.raises(OccdiffError, match="threads"):
        configure_threads(0)
    assert configure_threads(None) >= 1
    info = describe_machine(torch.device("cpu"))
    assert {"platform", "cpu_count", "torch", "numpy", "device"} <= set(info)


def test_bad_max_batch_samples(model_dir: Path) -> None:
    with pytest.raises(FieldValueError, match="max_batch_samples"):
        Engine.from_dir(model_dir, device="cpu", max_batch_samples=0)


def _bench_engine(out: Path, precisions: str) -> int:
    from occdiff.cli import main

    return main(["bench", "engine", "--preset", "tiny", "--batch", "1,2", "--steps", "1", "--repeats", "1",
                 "--threads", "1", "--baseline-batch", "1", "--precision", precisions, "--json", str(out)])


@pytest.mark.slow
def test_bench_engine_cli(tmp_path: Path) -> None:
    import json

    out = tmp_path / "engine.json"
    assert _bench_engine(out, "fp32") == 0
    res = json.loads(out.read_text())
    entry = res["presets"]["tiny"]
    assert entry["parameters"] > 0 and entry["gflop_per_forward"] > 0
    assert set(entry["engine"]) == {"fp32"} and set(entry["baseline"]) == {"1"}
    assert set(entry["engine"]["fp32"]) == {"1", "2"} and entry["engine"]["fp32"]["2"]["step_ms"] > 0
    assert {"fp32_throughput_b2_over_b1", "fp32_plain_over_engine_b1_best"} <= set(entry["ratios"])
    assert {"platform", "cpu_count", "torch", "numpy", "loadavg_before"} <= set(res["machine"])


def test_bench_engine_cli_times_bf16_beside_fp32(tmp_path: Path, requires_cpu_bf16: None) -> None:
    import json

    out = tmp_path / "engine.json"
    assert _bench_engine(out, "fp32,bf16") == 0
    entry = json.loads(out.read_text())["presets"]["tiny"]
    assert set(entry["engine"]) == {"fp32", "bf16"} and set(entry["engine"]["bf16"]) == {"1", "2"}
    assert "bf16_plain_over_engine_b1_best" in entry["ratios"]


def test_bench_engine_cli_refuses_bf16_on_a_cpu_without_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setenv("OCCDIFF_CPU_BF16", "0")
    out = tmp_path / "engine.json"
    assert _bench_engine(out, "fp32,bf16") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--precision bf16 cannot run on cpu" in err[0] and "OCCDIFF_CPU_BF16" in err[0]
    assert not out.exists()


def test_run_with_probability(engine: Engine) -> None:
    from dataclasses import replace

    from occdiff.model.sampler import row_generators, sample_inpainting

    asking = replace(job(1, 2), probability=True)
    jobs = [asking, job(2, 2), replace(job(3, 1), probability=True)]  # 5 rows: two chunks of at most 3
    pairs = engine.run_with_probability(jobs)
    plain = engine.run(jobs)
    assert len(pairs) == 3 and pairs[1][1] is None
    for (masks, _), ref in zip(pairs, plain, strict=True):
        assert np.array_equal(masks, ref)  # the samples are what run() gives
    p = pairs[0][1]
    assert p is not None and p.shape == GEO.shape and p.dtype == np.float32
    assert p.min() >= 0.0 and p.max() <= 1.0
    assert np.all(p[asking.occupied] == 1.0) and np.all(p[asking.free] == 0.0)
    # the first step's clean estimate, averaged over the job's samples, in the card's value encoding
    first: list = []
    sample_inpainting(engine.unet, engine.card, torch.from_numpy(asking.occupied)[None].repeat(2, 1, 1, 1),
                      torch.from_numpy(asking.free)[None].repeat(2, 1, 1, 1), row_generators(1, 2, engine.device),
                      steps=3, settings=engine.settings, on_x0=lambda i, x0: first.append(x0) if i == 0 else None)
    expected = ((first[0].mean(dim=0) + 1.0) / 2.0).clamp(0, 1).numpy()
    unknown = ~(asking.occupied | asking.free)
    assert np.allclose(p[unknown], expected[unknown], atol=1e-5)
    # a job's probability does not depend on its batch companions
    (_, alone), = engine.run_with_probability([asking])
    assert np.allclose(alone, p, atol=1e-6)


def test_the_cards_calibration_map_shapes_the_probability_cube(model_dir: Path, engine: Engine) -> None:
    """A card with a calibration map: the served probability cube is the map of the network's estimate on
    unobserved voxels (observed ones stay exactly 0 / 1); ``calibrate=False`` serves the estimate itself."""
    from dataclasses import replace

    from occdiff.model.unet import load_model
    from occdiff.shared.calibration import CalibrationMap

    unet, card = load_model(model_dir)
    cmap = CalibrationMap((0.2, 0.6), (0.1, 0.9))  # stretch: 0.4 -> 0.5, below 0.2 -> 0.1, above 0.6 -> 0.9
    card.calibration = {"probability": cmap.to_dict()}
    calibrated = Engine(unet, card, device="cpu", threads=1, max_batch_samples=3)
    raw = Engine(unet, card, device="cpu", threads=1, max_batch_samples=3, calibrate=False)
    assert calibrated.calibration == cmap and raw.calibration is None and engine.calibration is None
    asking = replace(job(4, 2), probability=True)
    (m_cal, p_cal), = calibrated.run_with_probability([asking])
    (m_raw, p_raw), = raw.run_with_probability([asking])
    (m_ref, p_ref), = engine.run_with_probability([asking])
    assert np.array_equal(m_cal, m_raw) and np.array_equal(m_raw, m_ref)  # the samples do not change
    assert np.allclose(p_raw, p_ref, atol=1e-6)
    unknown = ~(asking.occupied | asking.free)
    assert np.allclose(p_cal[unknown], np.interp(p_raw[unknown], cmap.x, cmap.y), atol=1e-6)
    assert not np.allclose(p_cal[unknown], p_raw[unknown], atol=1e-3)
    assert np.all(p_cal[asking.occupied] == 1.0) and np.all(p_cal[asking.free] == 0.0)


def test_run_values_are_what_run_thresholds(engine: Engine) -> None:
    """The raw final values, cut at the card's threshold, are exactly the samples ``run`` returns; observed
    voxels hold their observations' values."""
    jobs = [job(11, 2, steps=2), job(12, 1, steps=2)]
    values = engine.run_values(jobs)
    masks = engine.run(jobs)
    enc = engine.card.value_encoding
    for j, v, m in zip(jobs, values, masks, strict=True):
        assert v.dtype == np.float32 and v.shape == m.shape
        assert np.array_equal(v > engine.card.threshold, m)
        assert np.all(v[:, j.occupied] == enc["occupied"]) and np.all(v[:, j.free] == enc["free"])


def test_a_cube_with_no_free_voxel_takes_the_cards_occupied_only_map(model_dir: Path) -> None:
    """The card's occupied-only probability map applies to a job whose observation has no free voxel, the
    general map to the others, in one batch; without a regime map both take the general one."""
    from dataclasses import replace

    from occdiff.model.unet import load_model
    from occdiff.shared.calibration import CalibrationMap

    unet, card = load_model(model_dir)
    general, regime = CalibrationMap((0.0, 1.0), (0.2, 0.2)), CalibrationMap((0.0, 1.0), (0.7, 0.7))
    card.calibration = {"probability": general.to_dict(), "occupied_only": {"probability": regime.to_dict()}}
    engine = Engine(unet, card, device="cpu", threads=1, max_batch_samples=3)
    assert engine.calibration == general and engine.calibration_occupied_only == regime
    with_free = replace(job(5, 2), probability=True)
    occupied_only = replace(with_free, free=np.zeros_like(with_free.free), seed=6)
    (_, p_free), (m_occ, p_occ) = engine.run_with_probability([with_free, occupied_only])
    assert np.allclose(p_free[~(with_free.occupied | with_free.free)], 0.2, atol=1e-6)
    assert np.allclose(p_occ[~occupied_only.occupied], 0.7, atol=1e-6)
    assert np.all(m_occ[:, occupied_only.occupied])
    card.calibration = {"probability": general.to_dict()}
    plain = Engine(unet, card, device="cpu", threads=1, max_batch_samples=3)
    assert plain.calibration_occupied_only == general
    (_, p_plain), = plain.run_with_probability([occupied_only])
    assert np.allclose(p_plain[~occupied_only.occupied], 0.2, atol=1e-6)


@pytest.mark.slow
def test_bench_engine_times_compiled_beside_eager(tmp_path: Path) -> None:
    """``--compile off,on``: the eager and the torch.compile'd engine in one run, with the speed-up."""
    import json

    from occdiff.cli import main

    out = tmp_path / "engine.json"
    assert main(["bench", "engine", "--preset", "tiny", "--batch", "2", "--steps", "1", "--repeats", "1",
                 "--threads", "1", "--no-baseline", "--compile", "off,on", "--json", str(out)]) == 0
    res = json.loads(out.read_text())
    entry = res["presets"]["tiny"]
    assert set(entry["engine"]) == {"fp32", "fp32+compile"} and res["compile"] == [False, True]
    assert entry["engine"]["fp32+compile"]["2"]["step_ms"] > 0 and entry["engine"]["fp32"]["2"]["warmup_s"] > 0
    assert entry["ratios"]["fp32+compile_speedup_b2"] > 0


def test_row_symmetry_walks_the_square_then_wraps() -> None:
    from occdiff.server.engine import row_symmetry

    square = [row_symmetry(k, GEO) for k in range(9)]
    assert square[:8] == [(0, False), (1, False), (2, False), (3, False), (0, True), (1, True), (2, True), (3, True)]
    assert square[8] == square[0]
    oblong = CubeGeometry(shape=(5, 16, 8), voxel_size=0.1, z_below=0.3)
    assert [row_symmetry(k, oblong) for k in range(4)] == [(0, False), (2, False), (0, True), (2, True)]


def test_turned_rows_turn_back_exactly() -> None:
    from occdiff.server.engine import _turn_rows, row_symmetry

    x = torch.arange(8 * 5 * 16 * 16, dtype=torch.float32).reshape(8, 5, 16, 16)
    turns = [row_symmetry(k, GEO) for k in range(8)]
    turned = _turn_rows(x, turns)
    assert torch.equal(_turn_rows(turned, turns, inverse=True), x)
    # the 8 views of one row are 8 different arrangements (a square has no repeated symmetry)
    views = _turn_rows(x[:1].repeat(8, 1, 1, 1), turns)
    assert len({v.numpy().tobytes() for v in views}) == 8
    assert torch.equal(views[1], torch.rot90(x[0], 1, dims=(1, 2))) and torch.equal(views[4], torch.flip(x[0], (2,)))


def test_symmetry_predicts_each_sample_on_its_own_view(model_dir: Path, engine: Engine) -> None:
    """With symmetry, sample 0 is the plain prediction, sample k the plain prediction of the cube turned by the
    k-th symmetry, turned back; observations are kept, grouping still changes nothing, and the probability
    cube is the mean of the views' first estimates turned back."""
    from dataclasses import replace

    from occdiff.model.sampler import row_generators, sample_inpainting
    from occdiff.server.engine import _turn_rows, row_symmetry

    sym = Engine.from_dir(model_dir, device="cpu", threads=1, max_batch_samples=3, symmetry=True)
    assert sym.symmetry and not engine.symmetry  # the tiny card says no; the argument overrides it
    target = job(7, 5)
    out = sym.run([target])[0]
    plain = engine.run([target])[0]
    assert np.array_equal(out[0], plain[0]) and not np.array_equal(out[1:], plain[1:])
    assert out[:, target.occupied].all() and not out[:, target.free].any()
    k = 3
    quarter, mirror = row_symmetry(k, GEO)
    turned = Job(occupied=_turn_rows(torch.from_numpy(target.occupied)[None], [(quarter, mirror)])[0].numpy(),
                 free=_turn_rows(torch.from_numpy(target.free)[None], [(quarter, mirror)])[0].numpy(),
                 n_samples=5, steps=3, sampler="ddpm", seed=7)
    ref = engine.run([turned])[0][k]
    back = _turn_rows(torch.from_numpy(ref)[None], [(quarter, mirror)], inverse=True)[0].numpy()
    assert np.array_equal(out[k], back)
    grouped = sym.run([job(3, 2), target, job(4, 3)])[1]
    assert np.array_equal(grouped, out)
    (masks, prob), = sym.run_with_probability([replace(target, probability=True)])
    assert np.array_equal(masks, out) and prob is not None
    assert np.all(prob[target.occupied] == 1.0) and np.all(prob[target.free] == 0.0)
    # the probability cube averages each view's first clean estimate after turning it back
    turns = [row_symmetry(i, GEO) for i in range(5)]
    first: list = []
    sample_inpainting(engine.unet, engine.card, _turn_rows(torch.from_numpy(target.occupied)[None].repeat(5, 1, 1, 1),
                                                           turns),
                      _turn_rows(torch.from_numpy(target.free)[None].repeat(5, 1, 1, 1), turns),
                      row_generators(7, 5, engine.device), steps=3, settings=engine.settings,
                      on_x0=lambda i, x0: first.append(x0) if i == 0 else None)
    expected = ((_turn_rows(first[0], turns, inverse=True).mean(dim=0) + 1.0) / 2.0).clamp(0, 1).numpy()
    unknown = ~(target.occupied | target.free)
    assert np.allclose(prob[unknown], expected[unknown], atol=1e-5)


def test_the_card_sets_symmetry(model_dir: Path, tmp_path: Path) -> None:
    import json
    import shutil

    from occdiff.model.unet import ModelCard

    d = tmp_path / "sym"
    shutil.copytree(model_dir, d)
    card_path = d / "occdiff_model.json"
    card = json.loads(card_path.read_text())
    card_path.write_text(json.dumps(dict(card, symmetry=True)))
    assert Engine.from_dir(d, device="cpu", threads=1).symmetry
    assert not Engine.from_dir(d, device="cpu", threads=1, symmetry=False).symmetry
    with pytest.raises(ModelError, match="symmetry must be true or false"):
        ModelCard.from_dict(dict(card, symmetry="yes"))
