"""The one command-line pattern: a module with ``add_arguments(parser)`` and ``run(args) -> int``, heavy
imports inside ``run``, registered in a dispatch table (``occdiff`` COMMANDS, ``occdiff bench`` and
``occdiff eval`` TARGETS); a benchmark's ``python -m occdiff.bench.NAME`` goes through
``occdiff.bench.module_main``."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from occdiff.cli import COMMANDS
from occdiff.commands_bench import TARGETS as BENCH_TARGETS
from occdiff.eval.cli import TARGETS as EVAL_TARGETS

ROOT = Path(__file__).resolve().parents[1]
TABLES = {"occdiff": COMMANDS, "occdiff bench": BENCH_TARGETS, "occdiff eval": EVAL_TARGETS}
MODULES = sorted({module for table in TABLES.values() for module, _ in table.values()})
HEAVY = ("torch", "zenoh", "fastapi", "matplotlib")


@pytest.mark.parametrize("module", MODULES)
def test_every_registered_module_has_add_arguments_and_run(module):
    mod = importlib.import_module(module)
    assert callable(getattr(mod, "add_arguments", None)), f"{module} has no add_arguments(parser)"
    assert callable(getattr(mod, "run", None)), f"{module} has no run(args)"


def test_every_runnable_bench_module_is_a_target():
    targets = {module: name for name, (module, _) in BENCH_TARGETS.items()}
    for path in sorted((ROOT / "bench").glob("*.py")):
        text = path.read_text()
        if 'if __name__ == "__main__":' not in text:
            continue
        module = f"occdiff.bench.{path.stem}"
        assert targets.get(module) == path.stem.replace("_", "-"), f"{module} is not occdiff bench {path.stem}"
        assert "module_main(add_arguments, run" in text, f"{path.name}: python -m goes through module_main"


def test_bench_help_lists_every_target():
    out = subprocess.run([sys.executable, "-m", "occdiff", "bench", "--help"], capture_output=True, text=True,
                         check=True).stdout
    for name in BENCH_TARGETS:
        assert f"    {name}" in out, name


def test_importing_the_command_modules_imports_no_heavy_library():
    code = (f"import importlib, sys; [importlib.import_module(m) for m in {MODULES!r}]; "
            f"print(*(m in sys.modules for m in {HEAVY!r}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False"] * len(HEAVY), dict(zip(HEAVY, out, strict=True))


@pytest.mark.parametrize("argv", [["-m", "occdiff", "bench", "security"], ["-m", "occdiff.bench.security"]],
                         ids=["occdiff-bench", "python-m"])
def test_a_project_error_is_one_line_and_status_2(argv):
    # security refuses long runs before anything heavy starts
    res = subprocess.run([sys.executable, *argv, "--rounds", "50"], capture_output=True, text=True, cwd=ROOT)
    assert res.returncode == 2
    assert res.stderr.count("\n") == 1 and "error: keep it short" in res.stderr, res.stderr


def _parsers(parser, path=("occdiff",)):
    """Every parser of the command tree with its command path, ``parser`` first."""
    import argparse

    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, (*path, name))


def test_every_command_and_target_prints_its_help():
    # a bare "%" in a help text makes argparse's --help raise TypeError instead of printing
    from occdiff.cli import build_parser

    seen = 0
    for path, parser in _parsers(build_parser()):
        text = parser.format_help()
        assert text.startswith("usage: " + " ".join(path)), path
        seen += 1
    assert seen > len(COMMANDS) + len(EVAL_TARGETS), seen
