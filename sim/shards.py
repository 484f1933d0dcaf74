"""The dataset on disk, read in one place: manifest, cube kinds, shards (numpy only).

The layout (written by :mod:`occdiff.sim.dataset`, read by training and evaluation)::

    manifest.json              format, generator version and params, geometry, per split: world ids and
                               seeds, counts per kind, shard files, unknown fractions
    train/shard-00000.npz      np.savez_compressed with arrays
    val/...  test/...            truth    (N, nz, nx, ny) uint8 ternary, FREE / OCCUPIED (UNKNOWN only
                                          outside the world)
                                 observed (N, nz, nx, ny) uint8 ternary, what the robot's map held
                                 origin   (N, 3) int64 lattice index (ix, iy, iz) of the cube's min corner
                                 world    (N,) int32 world id
                                 kind     (N,) uint8: 0 RC, 1 FC, 2 random free-space point (KIND_CODES)
                                 center   (N, 3) float32 cube centre (sensor position for RC), metres

This module imports only numpy and :mod:`occdiff.shared`, so training (:mod:`occdiff.train`) and
evaluation read datasets without the simulator's own dependencies.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from occdiff.shared.errors import DataError

__all__ = ["ARRAYS", "FORMAT", "KIND_CODES", "REQUIRED", "SPLITS", "iter_shards", "kind_codes", "read_manifest",
           "shard_paths"]

FORMAT = "occdiff-dataset/1"
ARRAYS = ("truth", "observed", "origin", "world", "kind", "center")
REQUIRED = ("truth", "observed", "origin", "world", "kind")  # datasets before ``center`` lack it
SPLITS = ("train", "val", "test")
#: cube kinds as stored in a shard's ``kind`` array
KIND_CODES = {"rc": 0, "fc": 1, "random": 2}
_KIND_ALIASES = {"rc": 0, "robot": 0, "robot-centric": 0, "fc": 1, "frontier": 1, "frontier-centric": 1,
                 "random": 2, "rand": 2, "free": 2}


def read_manifest(data_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """The dataset's ``manifest.json``; :class:`DataError` when missing, unreadable or of another format."""
    p = Path(data_dir) / "manifest.json"
    try:
        m: dict[str, Any] = json.loads(p.read_text())
    except FileNotFoundError:
        raise DataError(f"{data_dir}: no manifest.json (not a dataset directory, or still being generated; make "
                        "one with `occdiff data generate --worlds N --out DIR`)", field="data") from None
    except (OSError, ValueError) as exc:
        raise DataError(f"{p}: unreadable manifest: {exc}", field="data") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise DataError(f"{p}: format {m.get('format') if isinstance(m, dict) else None!r}, expected {FORMAT!r}",
                        field="data")
    return m


def kind_codes(kinds: Sequence[str | int] | None) -> list[int] | None:
    """The shard codes of ``kinds`` (names of :data:`KIND_CODES`, their aliases, or the codes themselves);
    None for None (every kind). :class:`DataError` for an unknown kind or an empty list."""
    if kinds is None:
        return None
    codes = []
    for k in kinds:
        code = _KIND_ALIASES.get(k.lower()) if isinstance(k, str) else (int(k) if int(k) in (0, 1, 2) else None)
        if code is None:
            raise DataError(f"unknown cube kind {k!r}: kinds are 'rc', 'fc' or 'random' (or 0, 1, 2)", field="kinds")
        codes.append(code)
    if not codes:
        raise DataError("kinds must name at least one cube kind ('rc', 'fc' or 'random')", field="kinds")
    return codes


def shard_paths(data_dir: str | os.PathLike[str], split: str) -> list[Path]:
    """The shard files of ``split``, in order; :class:`DataError` for an unknown split or none there."""
    if split not in SPLITS:
        raise DataError(f"unknown split {split!r}: one of {SPLITS}", field="split")
    d = Path(data_dir) / split
    paths = sorted(d.glob("shard-*[0-9].npz")) if d.is_dir() else []
    if not paths:
        raise DataError(f"{data_dir}: no shards (shard-*.npz) in {split}/", field="data")
    return paths


def iter_shards(data_dir: str | os.PathLike[str], split: str, *, arrays: Sequence[str] | None = None,
                required: Sequence[str] = REQUIRED) -> Iterator[dict[str, npt.NDArray[Any]]]:
    """Each shard of ``split`` in order, as a dict of its arrays (``arrays``: only those; None: all).

    Checked: every ``required`` array is there, ``truth`` and ``observed`` are the same ``(N, nz, nx, ny)``
    and every array read has ``N`` rows; a :class:`DataError` names the shard otherwise.
    """
    for p in shard_paths(data_dir, split):
        try:
            with np.load(p, allow_pickle=False) as z:
                missing = [k for k in required if k not in z.files]
                if missing:
                    raise DataError(f"{p}: missing array(s) {missing}", field="data")
                out = {k: z[k] for k in (z.files if arrays is None else [a for a in arrays if a in z.files])}
        except (OSError, ValueError) as exc:
            raise DataError(f"{p}: unreadable shard: {exc}", field="data") from None
        truth, observed = out.get("truth"), out.get("observed")
        if truth is not None and (truth.ndim != 4 or (observed is not None and observed.shape != truth.shape)):
            raise DataError(f"{p}: truth {truth.shape} and observed "
                            f"{None if observed is None else observed.shape} must be one (N, nz, nx, ny)", field="data")
        lengths = {k: len(v) for k, v in out.items()}
        if len(set(lengths.values())) > 1:
            raise DataError(f"{p}: arrays disagree on length: {lengths}", field="data")
        yield out
