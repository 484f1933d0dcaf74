"""A geometric occupancy prior computed from the observed masks, in torch, batched.

An optional extra input of the ``conditioned`` U-Net (card ``condition`` entry ``"geometric_prior"``):
the model then learns a residual over a strong hand-made completion instead of learning floors and
walls from scratch, which a CPU cannot train long enough for (docs/training.md, "Earlier model-type
comparison").

The rule follows the geometric-completion baseline of ``occdiff.eval.baselines`` (which the server may
not import): in the cube's own axes,

1. the floor is the layer with the most "observed occupied with observed free right above" cells
   (at least ``min_cells``); it is grown into unknown cells of that layer by 4-neighbour steps, at
   most ``grow`` of them, not through columns with an observed occupied voxel above the floor
   (walls) nor through observed free cells; likewise the ceiling (free right below), at least
   ``min_floor_to_ceiling`` layers above the floor;
2. a column with at least ``wall_min_voxels`` observed occupied voxels between floor and ceiling,
   the highest at least ``wall_min_top`` layers above the floor, and occupied in at least
   ``wall_min_share`` of its observed voxels there, is a wall: its unknown voxels from the floor
   layer to the ceiling layer become occupied.

Observed voxels keep their observation. Pure tensor code, no host synchronisation, any device.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

__all__ = ["PriorParams", "geometric_prior"]


@dataclass(frozen=True)
class PriorParams:
    """Lengths in voxels; see the module docstring."""

    min_cells: int = 20
    grow: int = 16
    floor_thickness: int = 2
    ceiling: bool = False
    min_floor_to_ceiling: int = 10
    wall_min_voxels: int = 2
    wall_min_top: int = 6
    wall_min_share: float = 0.3


def _surface(evidence: torch.Tensor, min_cells: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Per row: the layer with most evidence ``(B,)`` and whether it has enough ``(B,)``."""
    counts = evidence.sum(dim=(2, 3))
    best, z = counts.max(dim=1)
    return z, best >= min_cells


def _grow(seed: torch.Tensor, passable: torch.Tensor, steps: int) -> torch.Tensor:
    """4-neighbour dilation of ``seed`` ``(B, X, Y)`` inside ``passable``, ``steps`` times."""
    import torch
    import torch.nn.functional as F

    kernel = torch.tensor([[0.0, 1.0, 0.0], [1.0, 1.0, 1.0], [0.0, 1.0, 0.0]], device=seed.device)[None, None]
    x = seed.float()[:, None]
    allowed = (passable | seed).float()[:, None]
    for _ in range(steps):
        x = (F.conv2d(x, kernel, padding=1) > 0).float() * allowed
    return x[:, 0] > 0


def geometric_prior(occupied: torch.Tensor, free: torch.Tensor, params: PriorParams | None = None) -> torch.Tensor:
    """Completed occupancy ``(B, nz, nx, ny)`` bool from observed masks of that shape (bool or 0/1)."""
    import torch

    p = params or PriorParams()
    occ, fre = occupied > 0.5, free > 0.5
    unk = ~(occ | fre)
    b, nz = occ.shape[:2]
    z = torch.arange(nz, device=occ.device)

    zf, has_f = _surface(occ[:, :-1] & fre[:, 1:], p.min_cells)
    zc, has_c = _surface(occ[:, 1:] & fre[:, :-1], p.min_cells)
    zc = zc + 1
    has_c = has_c & (~has_f | (zc >= zf + p.min_floor_to_ceiling)) & p.ceiling
    lo = torch.where(has_f, zf + 1, torch.zeros_like(zf))
    hi = torch.where(has_c, zc, torch.full_like(zc, nz))
    slab = ((z[None] >= lo[:, None]) & (z[None] < hi[:, None]))[:, :, None, None]  # (B, nz, 1, 1)

    occ_s, free_s = occ & slab, fre & slab
    count = occ_s.sum(dim=1)
    seen = count + free_s.sum(dim=1)
    top = torch.where(occ_s, z[None, :, None, None] + 1, torch.zeros_like(z)[None, :, None, None]).amax(dim=1)
    wall = ((count >= p.wall_min_voxels) & (top - lo[:, None, None] >= p.wall_min_top)
            & (count >= p.wall_min_share * seen.clamp_min(1)))
    barrier = occ_s.any(dim=1)

    pred = occ.clone()
    rows = torch.arange(b, device=occ.device)
    bottom = torch.zeros_like(zf)
    top_layer = torch.full_like(zc, nz)
    for zs, has, down in ((zf, has_f, True), (zc, has_c, False)):
        nb = (zs + 1).clamp_max(nz - 1) if down else (zs - 1).clamp_min(0)
        seed = occ[rows, zs] & fre[rows, nb] & has[:, None, None]
        plane = _grow(seed, ~barrier & ~fre[rows, zs], p.grow)
        thick = p.floor_thickness - 1
        if down:
            layer = (z[None] <= zs[:, None]) & (z[None] >= zs[:, None] - thick)
        else:
            layer = (z[None] >= zs[:, None]) & (z[None] <= zs[:, None] + thick)
        pred |= unk & layer[:, :, None, None] & plane[:, None]
        if down:
            bottom = torch.where(has, (zs - thick).clamp_min(0), bottom)
        else:
            top_layer = torch.where(has, (zs + thick + 1).clamp_max(nz), top_layer)
    span = ((z[None] >= bottom[:, None]) & (z[None] < top_layer[:, None]))[:, :, None, None]
    pred |= unk & span & wall[:, None]
    return pred
