"""occdiff.bench: every benchmark, each writing its JSON (and, for some, a summary) to ``bench/results/``.
``occdiff bench engine`` and ``occdiff bench map`` run :mod:`occdiff.bench.engine` and
:mod:`occdiff.bench.map`; the others run as ``python -m occdiff.bench.NAME``. The results folder is data,
not part of the package."""
