"""OctoMap's binary octree stream (``OcTree::writeBinaryData``, the ``data`` of an
``octomap_msgs/msg/Octomap`` with ``binary: true``) from sets of occupied and free voxels. Pure
numpy, no pyoctomap.

The tree has 16 levels over keys ``k = lattice index + 32768`` per axis. Each inner node writes two
bytes, the 2-bit states of its children 0-3 then 4-7 (child ``c`` holds bit ``15 - level`` of
``x`` in bit 0 of ``c``, of ``y`` in bit 1, of ``z`` in bit 2): ``00`` no child, ``01`` free leaf,
``10`` occupied leaf, ``11`` inner node; then the inner children follow depth first. Eight leaf
children of one state are pruned into one leaf, as OctoMap's ``prune`` does.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.shared.errors import DataError

__all__ = ["TREE_DEPTH", "binary_octree", "read_binary_octree"]

TREE_DEPTH = 16
_MAX_KEY = 1 << 15
FREE, OCCUPIED, INNER = 1, 2, 3


def _spread_table() -> npt.NDArray[np.uint64]:
    """Bit ``b`` of a 16-bit key moved to bit ``3 b``, for every key."""
    v = np.arange(1 << TREE_DEPTH, dtype=np.uint64)
    out = np.zeros(len(v), dtype=np.uint64)
    for b in range(TREE_DEPTH):
        out |= ((v >> np.uint64(b)) & np.uint64(1)) << np.uint64(3 * b)
    return out


_SPREAD = _spread_table()


def _morton(keys: npt.NDArray[np.int64]) -> npt.NDArray[np.uint64]:
    """48-bit codes, three bits per level from the root: (z, y, x) bits of each level."""
    return _SPREAD[keys[:, 0]] | (_SPREAD[keys[:, 1]] << np.uint64(1)) | (_SPREAD[keys[:, 2]] << np.uint64(2))


def _runs(sorted_codes: npt.NDArray[np.uint64]) -> tuple[npt.NDArray[np.uint64], npt.NDArray[np.int64],
                                                          npt.NDArray[np.int64]]:
    """``np.unique(.., return_index, return_counts)`` of an already sorted array, without sorting."""
    n = len(sorted_codes)
    first = np.empty(n, dtype=bool)
    first[:1] = True
    np.not_equal(sorted_codes[1:], sorted_codes[:-1], out=first[1:])
    start = np.flatnonzero(first)
    return sorted_codes[start], start, np.diff(np.append(start, n))


def binary_octree(occupied: Any, free: Any) -> bytes:
    """The binary stream of the voxels ``occupied`` and ``free``, lattice indices ``(N, 3)``
    (``(ix, iy, iz)``, a voxel in both is taken as occupied)."""
    occ = np.asarray(occupied, dtype=np.int64).reshape(-1, 3)
    fre = np.asarray(free, dtype=np.int64).reshape(-1, 3)
    keys = np.concatenate([occ, fre]) + _MAX_KEY
    if len(keys) == 0:
        return b""
    if keys.min() < 0 or keys.max() >= 2 * _MAX_KEY:
        raise DataError("voxels lie outside OctoMap's 16-level key range (+-32768 voxels)", field="voxels")
    state = np.concatenate([np.full(len(occ), OCCUPIED, np.uint8), np.full(len(fre), FREE, np.uint8)])
    codes = _morton(keys)
    codes, first = np.unique(codes, return_index=True)  # occupied come first: they win ties
    state = state[first]
    inner_codes: list[npt.NDArray[np.uint64]] = []
    inner_levels: list[npt.NDArray[np.int64]] = []
    inner_bytes: list[npt.NDArray[np.uint16]] = []
    for level in range(TREE_DEPTH - 1, -1, -1):  # nodes at `level` are parents of (codes, state)
        parent = codes >> np.uint64(3)  # sorted, as codes are: siblings are runs
        digit = (codes & np.uint64(7)).astype(np.uint16)
        uniq, start, count = _runs(parent)
        bits = np.bitwise_or.reduceat(state.astype(np.uint16) << (2 * digit), start)
        same = np.zeros(len(uniq), dtype=bool)
        if level > 0:  # the root stays an inner node
            s0 = state[start]
            same = (count == 8) & (s0 != INNER)
            same &= np.minimum.reduceat(state, start) == np.maximum.reduceat(state, start)
        new_state = np.where(same, state[start], INNER).astype(np.uint8)
        keep = ~same
        inner_codes.append(uniq[keep] << np.uint64(3 * (TREE_DEPTH - level)))
        inner_levels.append(np.full(int(keep.sum()), level, dtype=np.int64))
        inner_bytes.append(bits[keep])
        codes, state = uniq, new_state
    c = np.concatenate(inner_codes)
    lv = np.concatenate(inner_levels)
    by = np.concatenate(inner_bytes)
    order = np.lexsort((lv, c))  # depth-first pre-order: by padded code, parents before children
    return by[order].astype("<u2").tobytes()


def read_binary_octree(data: bytes, resolution: float = 1.0) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.int64]]:
    """The inverse, for tests and tools: ``(occupied, free)`` lattice indices ``(N, 3)`` with pruned
    leaves expanded to their voxels."""
    buf = np.frombuffer(bytes(data), dtype="<u2")
    pos = 0
    occ: list[npt.NDArray[np.int64]] = []
    fre: list[npt.NDArray[np.int64]] = []

    def expand(key: tuple[int, int, int], level: int) -> npt.NDArray[np.int64]:
        n = 1 << (TREE_DEPTH - level)
        g = np.stack(np.meshgrid(np.arange(n), np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 3)
        return g + np.asarray(key, dtype=np.int64) - _MAX_KEY

    def node(key: tuple[int, int, int], level: int) -> None:
        nonlocal pos
        if pos >= len(buf):
            raise DataError("binary octree stream ends early", field="data")
        bits = int(buf[pos])
        pos += 1
        half = 1 << (TREE_DEPTH - level - 1)
        for c in range(8):
            s = (bits >> (2 * c)) & 3
            ck = (key[0] + (half if c & 1 else 0), key[1] + (half if c & 2 else 0), key[2] + (half if c & 4 else 0))
            if s == OCCUPIED:
                occ.append(expand(ck, level + 1))
            elif s == FREE:
                fre.append(expand(ck, level + 1))
            elif s == INNER:
                if level + 1 >= TREE_DEPTH:
                    raise DataError("binary octree deeper than 16 levels", field="data")
                node(ck, level + 1)

    if len(buf):
        node((0, 0, 0), 0)
    if pos != len(buf):
        raise DataError(f"binary octree stream has {len(buf) - pos} node(s) past its tree", field="data")
    empty = np.zeros((0, 3), dtype=np.int64)
    return (np.concatenate(occ) if occ else empty), (np.concatenate(fre) if fre else empty)
