"""Training cubes for the diffusion model: shards read into memory as packed bit-planes.

The dataset format and its one reader are :mod:`occdiff.sim.shards` (numpy only: training needs none of
the simulator's own dependencies).

A 23 x 64 x 64 cube is 94 kB as uint8 but 11.8 kB as one bit-plane, so 20k cubes with their
observations fit in ~0.7 GB instead of 5.6 GB. Batches are unpacked on demand.

Augmentation (90 degree x-y rotations, x-y flips, the same for a cube's truth and observation)
and observation hiding act on the unpacked numpy batch: cheap next to a U-Net step.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.shared.cube import FREE, OCCUPIED
from occdiff.shared.errors import DataError
from occdiff.sim.shards import iter_shards, kind_codes

__all__ = ["CubeSet", "augment_batch", "hide_observations", "load_cubes"]


@dataclass(frozen=True)
class CubeSet:
    """Cubes of one split, as packed bit-planes (``numpy.packbits`` over each C-order cube).

    Attributes:
        shape: ``(nz, nx, ny)`` of one cube.
        truth_occupied: ``(N, B)`` uint8, ground-truth occupied voxels.
        observed_occupied: ``(N, B)`` uint8, voxels the robot's map had observed occupied.
        observed_free: ``(N, B)`` uint8, voxels the robot's map had observed free.
        kind: ``(N,)`` uint8 (0 robot-centric, 1 frontier-centric, 2 random free-space point).
        world: ``(N,)`` int32 world id.
    """

    shape: tuple[int, int, int]
    truth_occupied: npt.NDArray[np.uint8]
    observed_occupied: npt.NDArray[np.uint8]
    observed_free: npt.NDArray[np.uint8]
    kind: npt.NDArray[np.uint8]
    world: npt.NDArray[np.int32]

    def __len__(self) -> int:
        return int(self.kind.shape[0])

    def _unpack(self, planes: npt.NDArray[np.uint8], idx: npt.NDArray[np.int64]) -> npt.NDArray[np.bool_]:
        n = int(np.prod(self.shape))
        bits = np.unpackbits(planes[idx], axis=1, count=n)
        return bits.view(bool).reshape((len(idx), *self.shape))

    def batch(self, idx: Any) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
        """``(truth_occupied, observed_occupied, observed_free)``, each ``(len(idx), nz, nx, ny)`` bool."""
        i = np.asarray(idx, dtype=np.int64).reshape(-1)
        return (self._unpack(self.truth_occupied, i), self._unpack(self.observed_occupied, i),
                self._unpack(self.observed_free, i))

    def observed_ternary(self, idx: Any) -> npt.NDArray[np.uint8]:
        """Observed cubes ``(len(idx), nz, nx, ny)`` uint8 ternary (UNKNOWN / FREE / OCCUPIED)."""
        _, occ, free = self.batch(idx)
        out = np.zeros(occ.shape, dtype=np.uint8)
        out[free] = FREE
        out[occ] = OCCUPIED
        return out

    def concat(self, other: CubeSet) -> CubeSet:
        """Both sets' cubes in one; :class:`DataError` when the cube shapes differ."""
        if other.shape != self.shape:
            raise DataError(f"cannot pool cubes of shape {self.shape} and {other.shape}", field="data")
        return CubeSet(self.shape, *(np.concatenate([a, b]) for a, b in (
            (self.truth_occupied, other.truth_occupied), (self.observed_occupied, other.observed_occupied),
            (self.observed_free, other.observed_free), (self.kind, other.kind), (self.world, other.world))))

    def select(self, mask: npt.NDArray[np.bool_]) -> CubeSet:
        """The cubes where ``mask`` (``(N,)`` bool) is true."""
        return CubeSet(self.shape, self.truth_occupied[mask], self.observed_occupied[mask],
                       self.observed_free[mask], self.kind[mask], self.world[mask])


def _pack(cubes: npt.NDArray[np.bool_]) -> npt.NDArray[np.uint8]:
    return np.packbits(cubes.reshape(cubes.shape[0], -1), axis=1)


def load_cubes(data_dir: str | Path, split: str, *, kinds: tuple[str, ...] | None = None,
               limit: int | None = None) -> CubeSet:
    """Read every shard of ``split`` (``train``, ``val`` or ``test``) into a :class:`CubeSet`.

    ``kinds`` keeps only those cube kinds (names of :data:`occdiff.sim.shards.KIND_CODES` or their aliases); ``limit`` stops after that
    many cubes (in shard order). Raises :class:`DataError` on a missing split, a shard without the
    agreed arrays, mismatched shapes, or no cubes left.
    """
    codes = kind_codes(kinds)
    parts: dict[str, list[npt.NDArray[Any]]] = {"t": [], "o": [], "f": [], "k": [], "w": []}
    shape: tuple[int, int, int] | None = None
    total = 0
    for shard in iter_shards(data_dir, split, arrays=("truth", "observed", "kind", "world"),
                             required=("truth", "observed", "kind", "world")):
        truth, observed = shard["truth"], shard["observed"]
        kind, world = shard["kind"].astype(np.uint8), shard["world"].astype(np.int32)
        cube_shape = (int(truth.shape[1]), int(truth.shape[2]), int(truth.shape[3]))
        if shape is not None and cube_shape != shape:
            raise DataError(f"{data_dir}/{split}: cube shape {cube_shape} differs from earlier shards' {shape}",
                            field="data")
        shape = cube_shape
        keep = np.ones(len(kind), dtype=bool) if codes is None else np.isin(kind, codes)
        if limit is not None:
            room = max(0, limit - total)
            keep &= np.cumsum(keep) <= room
        if not keep.any():
            continue
        truth, observed = truth[keep], observed[keep]
        parts["t"].append(_pack(truth == OCCUPIED))
        parts["o"].append(_pack(observed == OCCUPIED))
        parts["f"].append(_pack(observed == FREE))
        parts["k"].append(kind[keep])
        parts["w"].append(world[keep])
        total += int(keep.sum())
        if limit is not None and total >= limit:
            break
    if total == 0 or shape is None:
        raise DataError(f"{data_dir}/{split}: no cubes of kinds {kinds}", field="data")
    return CubeSet(shape, np.concatenate(parts["t"]), np.concatenate(parts["o"]), np.concatenate(parts["f"]),
                   np.concatenate(parts["k"]), np.concatenate(parts["w"]))


def augment_batch(arrays: tuple[npt.NDArray[np.bool_], ...], rng: np.random.Generator
                  ) -> tuple[npt.NDArray[np.bool_], ...]:
    """Rotate each cube by a random multiple of 90 degrees about z and flip it in y at random.

    All ``arrays`` are ``(B, nz, nx, ny)`` and get the same transform per cube (truth and
    observation stay aligned). Rotations need ``nx == ny``; otherwise only flips are drawn.
    """
    b, _, nx, ny = arrays[0].shape
    k = rng.integers(0, 4, size=b) if nx == ny else np.zeros(b, dtype=np.int64)
    flip = rng.random(b) < 0.5
    out = tuple(a.copy() for a in arrays)
    for i in range(b):
        for a in out:
            c = np.rot90(a[i], int(k[i]), axes=(1, 2))
            a[i] = c[:, :, ::-1] if flip[i] else c
    return out


def hide_observations(occupied: npt.NDArray[np.bool_], free: npt.NDArray[np.bool_], rng: np.random.Generator,
                      p: float) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.bool_]]:
    """With probability ``p`` per cube, forget every observation beyond a random vertical plane.

    Simulates a robot that has seen less of the cube (more unknown space to learn from than the
    simulated trajectories give). The plane passes through a random point of the middle half of
    the cube with a random direction; only observations on its far side are dropped.
    Arrays ``(B, nz, nx, ny)`` bool; returns new arrays.
    """
    occupied, free = occupied.copy(), free.copy()
    b, _, nx, ny = occupied.shape
    gx, gy = np.meshgrid(np.arange(nx) - nx / 2, np.arange(ny) - ny / 2, indexing="ij")
    for i in np.flatnonzero(rng.random(b) < p):
        ang = rng.uniform(0, 2 * np.pi)
        off = rng.uniform(-0.25, 0.25) * min(nx, ny)
        gone = (gx * np.cos(ang) + gy * np.sin(ang)) > off
        occupied[i][:, gone] = False
        free[i][:, gone] = False
    return occupied, free
