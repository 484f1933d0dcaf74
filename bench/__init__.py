"""occdiff.bench: every benchmark, each writing its JSON (and, for some, a summary) to ``bench/results/``.

Each benchmark is a module exposing ``add_arguments(parser)`` and ``run(args) -> int`` (heavy imports
inside ``run``), registered as ``occdiff bench TARGET`` in :data:`occdiff.commands_bench.TARGETS`
(the module's name with ``-`` for ``_``). ``python -m occdiff.bench.NAME`` runs the same module with
the same flags through :func:`module_main`. The results folder is data, not part of the package.
:func:`write_json` writes a benchmark's JSON."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["module_main", "write_json"]


def write_json(path: Path, record: Any, *, indent: int = 1, end: str = "") -> None:
    """Write ``record`` to ``path`` as JSON indented by ``indent`` and followed by ``end``, creating the
    folder first."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record, indent=indent) + end)


def module_main(add_arguments: Callable[[argparse.ArgumentParser], None],
                run: Callable[[argparse.Namespace], int | None], description: str | None = None, *,
                raw_description: bool = False, argv: Sequence[str] | None = None) -> int:
    """The ``python -m occdiff.bench.NAME`` entry of a benchmark: parse ``argv`` (default the command
    line) with the module's ``add_arguments`` and call its ``run``, errors handled as ``occdiff`` does
    (one line and status 2 for an error of the project's tree). ``raw_description`` keeps the
    description's line breaks in ``--help``."""
    from occdiff.cli import run_guarded

    formatter = argparse.RawDescriptionHelpFormatter if raw_description else argparse.HelpFormatter
    parser = argparse.ArgumentParser(description=description, formatter_class=formatter)
    add_arguments(parser)
    return run_guarded(parser.prog, run, parser.parse_args(argv))
