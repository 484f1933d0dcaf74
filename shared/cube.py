"""The cube: the contract between client and server.

A cube is an axis-aligned block of the map's voxel lattice, indexed ``[z, x, y]`` (the height
layers are the U-Net's channels). Its corner lies on the lattice, so cutting and merging never
resample. The default is 23 x 64 x 64 voxels of 0.1 m: 6.4 m x 6.4 m in x, y and 2.3 m in z, from
1.3 m below to 1.0 m above the centre height.

Each voxel is unknown, free or occupied (:data:`UNKNOWN`, :data:`FREE`, :data:`OCCUPIED`, uint8).
On the wire a ternary cube travels as two ``numpy.packbits`` bit-planes over the C-order
``[z, x, y]`` array: observed occupied and observed free; unknown is neither bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.shared.errors import ConflictingVoxels, GeometryError, ShapeMismatch

__all__ = [
    "DEFAULT_GEOMETRY",
    "FREE",
    "OCCUPIED",
    "UNKNOWN",
    "CubeGeometry",
    "check_bitplanes",
    "check_plane_length",
    "from_bitplanes",
    "from_masks",
    "pack_mask",
    "packed_length",
    "to_bitplanes",
    "unpack_mask",
]

UNKNOWN: int = 0
FREE: int = 1
OCCUPIED: int = 2

BoolArray = npt.NDArray[np.bool_]
TernaryArray = npt.NDArray[np.uint8]

MAX_VOXELS = 1 << 24  # 16.7 M voxels per cube: far above any sane geometry, bounds decode memory


@dataclass(frozen=True)
class CubeGeometry:
    """Shape and placement rule of a cube.

    Attributes:
        shape: ``(nz, nx, ny)`` voxels, array order ``[z, x, y]``.
        voxel_size: edge of one voxel, metres.
        z_below: metres from the cube's bottom face up to its centre height. The top face lies
            ``nz * voxel_size - z_below`` above the centre.
    """

    shape: tuple[int, int, int] = (23, 64, 64)
    voxel_size: float = 0.1
    z_below: float = 1.3

    def __post_init__(self) -> None:
        if len(self.shape) != 3 or not all(isinstance(s, int) and not isinstance(s, bool) for s in self.shape):
            raise GeometryError(f"shape must be three ints (z, x, y), got {self.shape!r}", field="shape")
        if any(s < 1 for s in self.shape):
            raise GeometryError(f"shape entries must be >= 1, got {self.shape!r}", field="shape")
        if math.prod(self.shape) > MAX_VOXELS:
            raise GeometryError(f"cube of {math.prod(self.shape)} voxels exceeds {MAX_VOXELS}", field="shape")
        if not (isinstance(self.voxel_size, float | int) and math.isfinite(self.voxel_size) and self.voxel_size > 0):
            raise GeometryError(f"voxel_size must be a positive finite number, got {self.voxel_size!r}",
                                field="voxel_size")
        height = self.shape[0] * self.voxel_size
        if not (isinstance(self.z_below, float | int) and math.isfinite(self.z_below)
                and 0 <= self.z_below <= height):
            raise GeometryError(f"z_below must lie in [0, {height:g}] m, got {self.z_below!r}", field="z_below")
        # one form for every equal geometry: a tuple of ints and floats, so it encodes the same bytes
        object.__setattr__(self, "shape", tuple(int(s) for s in self.shape))
        object.__setattr__(self, "voxel_size", float(self.voxel_size))
        object.__setattr__(self, "z_below", float(self.z_below))

    @property
    def nz(self) -> int:
        return self.shape[0]

    @property
    def nx(self) -> int:
        return self.shape[1]

    @property
    def ny(self) -> int:
        return self.shape[2]

    @property
    def n_voxels(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]

    @property
    def z_above(self) -> float:
        """Metres from the centre height up to the top face."""
        return self.nz * self.voxel_size - self.z_below

    @property
    def extent(self) -> tuple[float, float, float]:
        """Size in metres along map x, y, z."""
        return (self.nx * self.voxel_size, self.ny * self.voxel_size, self.nz * self.voxel_size)

    def origin_for_center(self, center: Any) -> tuple[int, int, int]:
        """Lattice index ``(ix, iy, iz)`` of the min corner of the cube nearest ``center``.

        ``center`` is ``(x, y, z)`` in metres, map frame; voxel ``i`` spans ``[i, i + 1) * voxel_size``.
        """
        c = np.asarray(center, dtype=np.float64).reshape(-1)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise GeometryError(f"center must be three finite numbers, got {center!r}", field="center")
        vs = self.voxel_size
        ix = int(round(c[0] / vs - self.nx / 2))
        iy = int(round(c[1] / vs - self.ny / 2))
        iz = int(round((c[2] - self.z_below) / vs))
        return (ix, iy, iz)

    def origin_metres(self, origin: tuple[int, int, int]) -> tuple[float, float, float]:
        """Map-frame position (metres) of the min corner of the cube at lattice index ``origin``."""
        return (origin[0] * self.voxel_size, origin[1] * self.voxel_size, origin[2] * self.voxel_size)

    def center_metres(self, origin: tuple[int, int, int]) -> tuple[float, float, float]:
        """Map-frame centre (x, y at mid-cube, z at the centre height) of the cube at ``origin``."""
        vs = self.voxel_size
        return ((origin[0] + self.nx / 2) * vs, (origin[1] + self.ny / 2) * vs, origin[2] * vs + self.z_below)

    def to_dict(self) -> dict[str, Any]:
        return {"shape": list(self.shape), "voxel_size": float(self.voxel_size), "z_below": float(self.z_below)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CubeGeometry:
        shape = d["shape"]
        return cls(shape=(int(shape[0]), int(shape[1]), int(shape[2])), voxel_size=float(d["voxel_size"]),
                   z_below=float(d["z_below"]))


DEFAULT_GEOMETRY = CubeGeometry()


def packed_length(shape: tuple[int, ...]) -> int:
    """Bytes of one ``numpy.packbits`` bit-plane of an array of ``shape``."""
    return (math.prod(shape) + 7) // 8


def pack_mask(mask: npt.ArrayLike) -> bytes:
    """Pack a boolean array (C order) into bytes, most significant bit first."""
    return np.packbits(np.asarray(mask, dtype=bool).reshape(-1)).tobytes()


def check_plane_length(data: bytes, shape: tuple[int, int, int], *, field: str = "mask") -> None:
    """Raise :class:`ShapeMismatch` unless ``data`` is one bit-plane of an array of ``shape``."""
    expected = packed_length(shape)
    if len(data) != expected:
        raise ShapeMismatch(
            f"{field}: bit-plane has {len(data)} bytes, shape {tuple(shape)} needs {expected}", field=field
        )


def unpack_mask(data: bytes, shape: tuple[int, int, int], *, field: str = "mask") -> BoolArray:
    """Unpack a bit-plane made by :func:`pack_mask`; raises :class:`ShapeMismatch` on a wrong length."""
    check_plane_length(data, shape, field=field)
    bits = np.unpackbits(np.frombuffer(data, dtype=np.uint8), count=math.prod(shape))
    return bits.view(bool).reshape(shape)


def to_bitplanes(cube: npt.ArrayLike) -> tuple[bytes, bytes]:
    """Ternary cube ``[z, x, y]`` (uint8: UNKNOWN, FREE, OCCUPIED) to ``(occupied, free)`` bit-planes."""
    arr = np.asarray(cube)
    if arr.ndim != 3:
        raise GeometryError(f"a cube has 3 dimensions [z, x, y], got shape {arr.shape}", field="cube")
    bad = (arr != UNKNOWN) & (arr != FREE) & (arr != OCCUPIED)
    if bad.any():
        raise GeometryError(f"cube values must be 0 (unknown), 1 (free) or 2 (occupied); found "
                            f"{np.unique(arr[bad])[:5].tolist()}", field="cube")
    return pack_mask(arr == OCCUPIED), pack_mask(arr == FREE)


def check_bitplanes(occupied: bytes, free: bytes, shape: tuple[int, int, int]) -> None:
    """Raise unless ``occupied`` and ``free`` are bit-planes of ``shape`` (:class:`ShapeMismatch`) with
    no voxel in both (:class:`ConflictingVoxels`). Works on the packed bytes: nothing is unpacked
    unless they conflict."""
    check_plane_length(occupied, shape, field="occupied")
    check_plane_length(free, shape, field="free")
    both = np.bitwise_and(np.frombuffer(occupied, dtype=np.uint8), np.frombuffer(free, dtype=np.uint8))
    n = math.prod(shape)
    if n % 8:
        both[-1] &= (0xFF << (8 - n % 8)) & 0xFF  # the padding bits of the last byte are no voxels
    if both.any():
        bits = np.unpackbits(both, count=n).view(bool).reshape(shape)
        idx = tuple(int(i) for i in np.argwhere(bits)[0])
        raise ConflictingVoxels(
            f"{int(bits.sum())} voxel(s) marked both occupied and free, first at [z, x, y] = {idx}",
            field="occupied",
        )


def from_masks(occupied: BoolArray, free: BoolArray) -> TernaryArray:
    """The ternary cube of an observed-occupied and an observed-free mask that do not overlap."""
    cube = np.zeros(occupied.shape, dtype=np.uint8)
    cube[free] = FREE
    cube[occupied] = OCCUPIED
    return cube


def from_bitplanes(occupied: bytes, free: bytes, shape: tuple[int, int, int]) -> TernaryArray:
    """Inverse of :func:`to_bitplanes`; raises on a wrong length or a voxel both occupied and free."""
    check_bitplanes(occupied, free, shape)
    return from_masks(unpack_mask(occupied, shape, field="occupied"), unpack_mask(free, shape, field="free"))
