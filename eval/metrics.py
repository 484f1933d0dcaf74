"""Metrics of predicted occupancy against ground truth, on ternary cubes ``[z, x, y]``.

Every function takes boolean *occupied* masks (``True`` = occupied) of one cube ``(nz, nx, ny)`` or a
batch ``(N, nz, nx, ny)``; ground truth holds only FREE / OCCUPIED inside the world, so "not occupied"
is the negative class. A ``region`` mask (same shape) restricts a metric to some voxels, e.g. the part
of the cube the robot had not observed (``observed == UNKNOWN``).

- IoU, precision, recall and F1 of occupied voxels are :mod:`occdiff.shared.metrics` (one definition for
  the robot's online scores, validation during training and evaluation).
- :func:`chamfer_distance`: symmetric Chamfer distance between occupied voxel centres, metres.
- :func:`occupancy_features` + :func:`polynomial_mmd`: a KID-style kernel distance between two *sets*
  of cubes (cubic polynomial kernel MMD, unbiased, on pooled occupancy features).
- :func:`height_slice_images`: the per-height-slice grey images that FID / KID (clean-fid, Inception)
  are computed on; the Inception part lives in :mod:`occdiff.eval.fid`.

Empty sets are defined, never NaN, so every result is JSON-able:

- a ratio whose denominator is zero (IoU with an empty union, precision with nothing predicted,
  recall with nothing true) is 1.0 when prediction and truth are *both* empty in the region (perfect
  agreement) and 0.0 otherwise (one side claims voxels the other does not have);
- Chamfer distance is 0.0 when both sets are empty and the cube's diagonal (the largest distance two
  voxels of the cube can have) when exactly one is empty.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from occdiff.shared.errors import GeometryError
from occdiff.shared.metrics import check_pair, occupied_mask

__all__ = [
    "chamfer_distance",
    "height_slice_images",
    "occupancy_features",
    "polynomial_mmd",
]

_MAX_GRAM = 6000  # rows of the shared kernel matrix in polynomial_mmd: 6000^2 float64 = 288 MB
FloatArray = npt.NDArray[np.float64]


def chamfer_distance(pred_occ: npt.ArrayLike, true_occ: npt.ArrayLike, *, voxel_size: float = 0.1,
                     region: npt.ArrayLike | None = None) -> float:
    """Symmetric Chamfer distance between the occupied voxels of two cubes, metres.

    The mean distance from each predicted voxel centre to the nearest true one and from each true
    one to the nearest predicted one, averaged: ``(mean_p d(p, T) + mean_t d(t, P)) / 2``. With
    ``region`` only voxels inside it count on both sides. Empty sets: 0.0 when both are empty, the
    cube diagonal ``voxel_size * sqrt(nz^2 + nx^2 + ny^2)`` when exactly one is.

    Args:
        pred_occ, true_occ: bool ``(nz, nx, ny)``, one cube.
        voxel_size: edge of one voxel, metres.
        region: optional bool mask ``(nz, nx, ny)``.
    """
    from scipy.spatial import cKDTree

    p, t, r = check_pair(pred_occ, true_occ, region)
    if p.ndim != 3:
        raise GeometryError(f"chamfer_distance takes one cube (nz, nx, ny), got shape {p.shape}", field="pred")
    if r is not None:
        p, t = p & r, t & r
    pi, ti = np.argwhere(p), np.argwhere(t)
    if len(pi) == 0 and len(ti) == 0:
        return 0.0
    if len(pi) == 0 or len(ti) == 0:
        return float(voxel_size * math.sqrt(sum(s * s for s in p.shape)))
    # distances in voxels on the integer lattice, scaled once at the end
    d_pt, _ = cKDTree(ti).query(pi, k=1)
    d_tp, _ = cKDTree(pi).query(ti, k=1)
    return float(voxel_size * 0.5 * (d_pt.mean() + d_tp.mean()))


def _block_means(occ: npt.NDArray[np.float32], nzb: int, block_xy: int) -> npt.NDArray[np.float32]:
    """Mean occupancy over ``nzb`` height bands (np.array_split) x ``block_xy``-voxel tiles in x, y."""
    n, nz, nx, ny = occ.shape
    if nx % block_xy or ny % block_xy:
        raise GeometryError(f"cube x, y sizes {nx}, {ny} must be multiples of the pooling tile {block_xy}",
                            field="block_xy")
    tiles = occ.reshape(n, nz, nx // block_xy, block_xy, ny // block_xy, block_xy).mean(axis=(3, 5))
    bands = [b.mean(axis=1) for b in np.array_split(tiles, min(nzb, nz), axis=1)]
    return np.stack(bands, axis=1).reshape(n, -1)


def occupancy_features(occ: npt.ArrayLike, *, z_bands: int = 4, block_xy: int = 8) -> npt.NDArray[np.float32]:
    """Pooled occupancy features of a batch of cubes, for :func:`polynomial_mmd`.

    Two parts, concatenated: the occupied fraction in each of ``z_bands`` height bands x
    ``block_xy``-voxel tiles in x, y (layout: where walls and floor are), and the occupied fraction of
    every height layer over the whole cube (vertical profile: floor, ceiling, wall height). Values in
    [0, 1].

    Args:
        occ: bool ``(N, nz, nx, ny)``.

    Returns:
        float32 ``(N, z_bands * (nx / block_xy) * (ny / block_xy) + nz)``.
    """
    a = occupied_mask("occ", occ)
    if a.ndim != 4:
        raise GeometryError(f"occupancy_features needs a batch (N, nz, nx, ny), got shape {a.shape}", field="occ")
    f = a.astype(np.float32)
    profile = f.mean(axis=(2, 3))
    return np.concatenate([_block_means(f, z_bands, block_xy), profile], axis=1)


def polynomial_mmd(feats_a: npt.ArrayLike, feats_b: npt.ArrayLike, *, n_subsets: int = 100,
                   subset_size: int = 1000, seed: int = 0) -> float:
    """Unbiased squared MMD with the cubic polynomial kernel ``k(u, v) = (u.v / d + 1)^3`` (KID).

    The kernel and the subset averaging are those of the Kernel Inception Distance (Binkowski et
    al. 2018): ``n_subsets`` random subsets of ``m = min(len(a), len(b), subset_size)`` rows drawn
    without replacement from each set; the estimate is their mean. It is about 0 for two samples of
    one distribution (it can be slightly negative: the estimator is unbiased) and grows as they part.

    Args:
        feats_a: ``(Na, d)`` features of one set (e.g. :func:`occupancy_features` of predicted cubes).
        feats_b: ``(Nb, d)`` features of the other (true cubes).
        seed: seeds the subset draws, so a rerun gives the same number.

    Raises:
        GeometryError: feature widths differ, or a set has fewer than 2 rows.
    """
    a = np.asarray(feats_a, dtype=np.float64)
    b = np.asarray(feats_b, dtype=np.float64)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[1]:
        raise GeometryError(f"feature sets must be (N, d) with one d, got {a.shape} and {b.shape}", field="feats")
    m = min(len(a), len(b), subset_size)
    if m < 2:
        raise GeometryError(f"the kernel distance needs at least 2 cubes per set, got {len(a)} and {len(b)}",
                            field="feats")
    d = a.shape[1]
    rng = np.random.default_rng(seed)
    na, nb = len(a), len(b)
    # one kernel matrix over both sets, indexed per subset, when that is cheaper than the subsets' own
    gram = None
    if (na + nb) ** 2 <= 3 * n_subsets * m * m and na + nb <= _MAX_GRAM:
        z = np.concatenate([a, b])
        gram = (z @ z.T / d + 1.0) ** 3
    total = 0.0
    for _ in range(n_subsets):
        ia = rng.choice(na, m, replace=False)
        ib = rng.choice(nb, m, replace=False)
        if gram is not None:
            kxx, kyy, kxy = gram[np.ix_(ia, ia)], gram[np.ix_(ib + na, ib + na)], gram[np.ix_(ia, ib + na)]
        else:
            x, y = a[ia], b[ib]
            kxx = (x @ x.T / d + 1.0) ** 3
            kyy = (y @ y.T / d + 1.0) ** 3
            kxy = (x @ y.T / d + 1.0) ** 3
        # unbiased: the within-set sums leave out the diagonal (a sample compared with itself)
        within = (kxx.sum() - np.trace(kxx) + kyy.sum() - np.trace(kyy)) / (m * (m - 1))
        total += within - 2.0 * kxy.mean()
    return float(total / n_subsets)


def height_slice_images(occ: npt.ArrayLike) -> npt.NDArray[np.uint8]:
    """One grey image per height layer of each cube: occupied 255, else 0.

    These are the images FID / KID are computed on (the paper scores its local occupancy grids with
    clean-fid; a cube's ``nz`` layers are its "channels", so each becomes one ``(nx, ny)`` image).

    Args:
        occ: bool ``(N, nz, nx, ny)`` or ``(nz, nx, ny)``.

    Returns:
        uint8 ``(N * nz, nx, ny)``, cube-major (all layers of cube 0 first).
    """
    a = occupied_mask("occ", occ)
    if a.ndim == 3:
        a = a[None]
    if a.ndim != 4:
        raise GeometryError(f"height_slice_images needs (N, nz, nx, ny) or (nz, nx, ny), got {a.shape}",
                            field="occ")
    return (a.reshape(-1, a.shape[2], a.shape[3]).astype(np.uint8) * 255).astype(np.uint8)
