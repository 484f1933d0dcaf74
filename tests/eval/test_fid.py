"""FID / KID over height-slice images: the formulas, the skip without weights, the torchscript path.

No real Inception weights exist offline, so the end-to-end test saves a small torchscript network
with the same interface (a ``layers`` module mapping ``(B, 3, 299, 299)`` in [-1, 1] to 2048
features) and runs the real loading, resizing and scoring code on it.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import linalg

from occdiff.eval.fid import SKIP_MESSAGE, frechet_distance, load_inception, resize_clean, slice_fid_kid
from occdiff.shared.errors import GeometryError, ModelError


def _reference_fid(a, b):
    sa, sb = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    root = np.real(linalg.sqrtm(sa @ sb))
    return float(((a.mean(0) - b.mean(0)) ** 2).sum() + np.trace(sa) + np.trace(sb) - 2 * np.trace(root))


@pytest.mark.parametrize(("na", "nb", "d"), [(40, 50, 6), (30, 25, 8)])
def test_frechet_distance_matches_the_matrix_square_root_form(na, nb, d):
    rng = np.random.default_rng(na)
    a, b = rng.normal(size=(na, d)), rng.normal(0.5, 2.0, size=(nb, d))
    assert frechet_distance(a, b) == pytest.approx(_reference_fid(a, b), rel=1e-8)
    assert frechet_distance(a, a) == pytest.approx(0.0, abs=1e-9)


def test_frechet_distance_with_fewer_samples_than_dimensions():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(6, 20))
    # shifting every sample by 3 along one axis leaves the covariance: FID = 3^2
    b = a + np.eye(20)[0] * 3.0
    assert frechet_distance(a, b) == pytest.approx(9.0, abs=1e-8)
    with pytest.raises(GeometryError):
        frechet_distance(a[:1], b)


def test_no_weights_skips_with_a_clear_message():
    occ = np.zeros((2, 23, 64, 64), dtype=bool)
    out = slice_fid_kid(occ, occ, inception=None)
    assert out == {"skipped": SKIP_MESSAGE}
    assert "--inception PATH" in SKIP_MESSAGE


def test_resize_clean_shape_and_range():
    img = np.zeros((64, 64), dtype=np.uint8)
    img[:, 10] = 255
    out = resize_clean(img)
    assert out.shape == (3, 299, 299) and out.dtype == np.float32
    assert out.min() >= 0 and out.max() <= 255 and out.max() > 200
    assert np.array_equal(out[0], out[2])


def test_resize_clean_equals_clean_fid_when_installed():
    resize = pytest.importorskip("cleanfid.resize")
    img = (np.random.default_rng(0).random((64, 64)) < 0.2).astype(np.uint8) * 255
    ref = resize.build_resizer("clean")(np.repeat(img[:, :, None], 3, axis=2))
    assert np.array_equal(resize_clean(img), ref.transpose(2, 0, 1))


@pytest.fixture(scope="module")
def fake_inception(tmp_path_factory):
    torch = pytest.importorskip("torch")
    torch.manual_seed(0)

    class Layers(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.proj = torch.nn.Linear(3 * 16 * 16, 2048)

        def forward(self, x):
            pooled = torch.nn.functional.adaptive_avg_pool2d(x, 16).flatten(1)
            return torch.relu(self.proj(pooled))

    class Net(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.layers = Layers()

        def forward(self, x):
            return self.layers(x)

    path = tmp_path_factory.mktemp("inception") / "inception-2015-12-05.pt"
    torch.jit.script(Net().eval()).save(str(path))
    return path


@pytest.mark.slow
def test_slice_fid_kid_end_to_end_on_a_torchscript_network(fake_inception):
    rng = np.random.default_rng(0)
    walls = np.zeros((4, 23, 64, 64), dtype=bool)
    walls[:, :, 10, :] = True
    walls |= rng.random(walls.shape) < 0.01
    floors = np.zeros_like(walls)
    floors[:, 3:] = rng.random((4, 20, 64, 64)) < 0.3
    same = slice_fid_kid(walls, walls, inception=fake_inception)
    apart = slice_fid_kid(walls, floors, inception=fake_inception)
    assert same["n_images_pred"] == same["n_images_true"] == 4 * 23
    assert same["fid"] == pytest.approx(0.0, abs=1e-6)
    assert apart["fid"] > 1.0 and apart["kid_x1000"] > 10 * abs(same["kid_x1000"])


def test_bad_weights_files_raise_model_error(tmp_path):
    with pytest.raises(ModelError, match="does not exist"):
        load_inception(tmp_path / "nope.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torchscript archive")
    with pytest.raises(ModelError, match="not clean-fid"):
        load_inception(junk)
