"""FID and KID of predicted cubes against true cubes, as the paper computed them (clean-fid).

The paper scores local occupancy grids with the clean-fid library: images go through clean-fid's
"clean" preprocessing (PIL bicubic resize to 299 x 299 in float, no quantisation) into the
Inception-v3 torchscript network ``inception-2015-12-05.pt`` (2048 pool features); FID is the Frechet
distance of the two feature Gaussians, KID the cubic polynomial kernel MMD (reported x 1000).

Here each height layer of each cube is one image (:func:`occdiff.eval.metrics.height_slice_images`),
grey replicated to RGB. Nothing downloads: the Inception weights file must be given
(``--inception PATH``); without one :func:`slice_fid_kid` returns ``{"skipped": reason}``.

torch and PIL are imported inside the functions, so importing this module stays light.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.eval.metrics import height_slice_images, polynomial_mmd
from occdiff.shared.errors import GeometryError, ModelError

__all__ = [
    "SKIP_MESSAGE",
    "frechet_distance",
    "inception_features",
    "load_inception",
    "resize_clean",
    "slice_fid_kid",
]

SKIP_MESSAGE = ("FID/KID skipped: no Inception weights given. Pass --inception PATH to clean-fid's "
                "torchscript Inception-v3 file (inception-2015-12-05.pt); nothing is downloaded.")

INCEPTION_SIZE = 299
FEATURE_DIM = 2048


def resize_clean(image: npt.NDArray[np.uint8]) -> npt.NDArray[np.float32]:
    """clean-fid's "clean" resize of one grey ``(h, w)`` uint8 image: ``(3, 299, 299)`` float32 in [0, 255].

    PIL bicubic on the float image (mode "F"), clipped, not re-quantised; grey becomes 3 equal channels.
    """
    from PIL import Image

    img = Image.fromarray(image.astype(np.float32))  # float32 2-D: PIL mode "F"
    out = np.asarray(img.resize((INCEPTION_SIZE, INCEPTION_SIZE), resample=Image.Resampling.BICUBIC)).clip(0, 255)
    return np.broadcast_to(out.astype(np.float32), (3, INCEPTION_SIZE, INCEPTION_SIZE)).copy()


def load_inception(path: str | Path, *, device: str = "cpu") -> Callable[[Any], Any]:
    """Load the torchscript Inception-v3 of clean-fid; returns ``f(batch (B, 3, 299, 299) in [0, 255]) -> (B, 2048)``.

    Raises:
        ModelError: the file is missing or is not a torchscript network with a ``layers`` module.
    """
    import torch

    p = Path(path)
    if not p.is_file():
        raise ModelError(f"Inception weights file {p} does not exist", field="inception")
    try:
        net = torch.jit.load(str(p), map_location=device).eval()  # type: ignore[no-untyped-call]
        layers = net.layers
    except (RuntimeError, AttributeError, ValueError) as exc:
        raise ModelError(f"{p} is not clean-fid's torchscript Inception-v3 ({exc.__class__.__name__}: "
                         f"{str(exc).splitlines()[0] if str(exc) else ''})", field="inception") from None

    def features(batch: Any) -> Any:
        # the network expects inputs in [-1, 1]; clean-fid maps [0, 255] with (x - 128) / 128
        with torch.inference_mode():
            out = layers.forward((batch.to(device) - 128.0) / 128.0)
        return out.reshape(batch.shape[0], -1)

    return features


def inception_features(images: npt.NDArray[np.uint8], model: Callable[[Any], Any], *,
                       batch_size: int = 32, progress: bool = False) -> npt.NDArray[np.float64]:
    """Inception pool features of grey images ``(M, h, w)`` uint8: ``(M, 2048)`` float64."""
    import torch

    feats: list[npt.NDArray[np.float64]] = []
    starts = range(0, len(images), batch_size)
    if progress:
        from occdiff.shared.progress import progress_bar

        starts = progress_bar(starts, desc="inception", unit="batch")
    for s in starts:
        batch = np.stack([resize_clean(im) for im in images[s:s + batch_size]])
        out = model(torch.from_numpy(batch))
        feats.append(out.detach().cpu().numpy().astype(np.float64))
    if not feats:
        return np.zeros((0, FEATURE_DIM))
    return np.concatenate(feats)


def frechet_distance(feats_a: npt.ArrayLike, feats_b: npt.ArrayLike) -> float:
    """Frechet distance between Gaussians fitted to two feature sets ``(N, d)`` (FID's formula).

    ``|mu_a - mu_b|^2 + tr(S_a) + tr(S_b) - 2 tr((S_a S_b)^(1/2))``. The last trace is computed
    exactly without a general matrix square root (which goes complex on the rank-deficient
    covariances of a few hundred images): with ``A``, ``B`` the centred features scaled by
    ``1 / sqrt(N - 1)`` (so ``S = A^T A``), the non-zero eigenvalues of ``S_a S_b`` are the squared
    singular values of ``A B^T``, so the trace is their sum (the nuclear norm). With more images
    than feature dimensions the symmetric form ``tr((S_a^(1/2) S_b S_a^(1/2))^(1/2))`` is cheaper.
    """
    a = np.asarray(feats_a, dtype=np.float64)
    b = np.asarray(feats_b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1] or len(a) < 2 or len(b) < 2:
        raise GeometryError(f"FID needs two (N >= 2, d) feature sets of one d, got {a.shape} and {b.shape}",
                            field="feats")
    mu_a, mu_b = a.mean(axis=0), b.mean(axis=0)
    ca = (a - mu_a) / np.sqrt(len(a) - 1)
    cb = (b - mu_b) / np.sqrt(len(b) - 1)
    d = a.shape[1]
    if max(len(a), len(b)) <= d:
        tr_sqrt = float(np.linalg.svd(ca @ cb.T, compute_uv=False).sum())
    else:
        w, v = np.linalg.eigh(ca.T @ ca)
        root_a = (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T
        inner = root_a @ (cb.T @ cb) @ root_a
        tr_sqrt = float(np.sqrt(np.clip(np.linalg.eigvalsh(inner), 0.0, None)).sum())
    diff = mu_a - mu_b
    return float(diff @ diff + (ca * ca).sum() + (cb * cb).sum() - 2.0 * tr_sqrt)


def slice_fid_kid(pred_occ: npt.ArrayLike, true_occ: npt.ArrayLike, *, inception: str | Path | None,
                  device: str = "cpu", batch_size: int = 32, seed: int = 0,
                  progress: bool = False) -> dict[str, Any]:
    """FID and KID x 1000 between the height-slice images of predicted and true cube sets.

    Args:
        pred_occ: bool ``(N, nz, nx, ny)`` predicted occupancy.
        true_occ: bool ``(M, nz, nx, ny)`` ground truth (need not be paired with ``pred_occ``).
        inception: path to clean-fid's ``inception-2015-12-05.pt``; ``None`` skips.

    Returns:
        ``{"fid", "kid_x1000", "n_images_pred", "n_images_true"}``, or ``{"skipped": SKIP_MESSAGE}``.
    """
    if inception is None:
        return {"skipped": SKIP_MESSAGE}
    model = load_inception(inception, device=device)
    fa = inception_features(height_slice_images(pred_occ), model, batch_size=batch_size, progress=progress)
    fb = inception_features(height_slice_images(true_occ), model, batch_size=batch_size, progress=progress)
    return {"fid": frechet_distance(fa, fb), "kid_x1000": 1000.0 * polynomial_mmd(fa, fb, seed=seed),
            "n_images_pred": len(fa), "n_images_true": len(fb)}
