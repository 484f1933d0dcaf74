"""occdiff.bench: every benchmark, each writing its JSON (and, for some, a summary) to ``bench/results/``.
``occdiff bench engine`` and ``occdiff bench map`` run :mod:`occdiff.bench.engine` and
:mod:`occdiff.bench.map`; the others run as ``python -m occdiff.bench.NAME``. The results folder is data,
not part of the package. :func:`write_json` writes a benchmark's JSON."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

__all__ = ["write_json"]


def write_json(path: Path, record: Any, *, indent: int = 1, end: str = "") -> None:
    """Write ``record`` to ``path`` as JSON indented by ``indent`` and followed by ``end``, creating the
    folder first."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=indent) + end)
