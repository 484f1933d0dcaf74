"""The layout rules of docs/architecture.md: packaging mapping, import directions, a light client."""

from __future__ import annotations

import ast
import functools
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE_DIRS = {"occdiff": "occdiff", "occdiff.shared": "shared", "occdiff.model": "model",
                "occdiff.server": "server", "occdiff.train": "train",
                "occdiff.client": "client", "occdiff.sim": "sim", "occdiff.eval": "eval",
                "occdiff.testing": "testing", "occdiff.bench": "bench"}


def _pyproject():
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _all_imports(path: Path) -> set[str]:
    """Every module name one file imports, at module level or inside functions (absolute imports only)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


@functools.cache
def _imports(folder: str) -> frozenset[str]:
    """Every module name imported anywhere under ``folder`` (parsed once per run)."""
    return frozenset().union(*(_all_imports(p) for p in (ROOT / folder).rglob("*.py")))


def test_every_package_folder_is_in_the_build_config():
    tool = _pyproject()["tool"]["setuptools"]
    assert tool["package-dir"] == PACKAGE_DIRS
    listed = set(tool["packages"])
    for name, folder in PACKAGE_DIRS.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            dotted = ".".join([name, *rel.parts]) if rel.parts else name
            assert dotted in listed, f"{dotted} ({init.parent}) is missing from [tool.setuptools] packages"
    for folder in PACKAGE_DIRS.values():
        for sub in (ROOT / folder).rglob("*.py"):
            assert (sub.parent / "__init__.py").exists(), f"{sub.parent} holds modules but no __init__.py"


# Which of occdiff's parts each part may import (besides itself): the layers of docs/architecture.md. Nothing
# imports upward; ``occdiff`` (the command line and its glue) and ``bench`` sit on top and may import every part.
MAY_IMPORT = {
    "shared": set(),
    "sim": {"shared"},
    "model": {"shared"},
    "client": {"shared", "sim"},
    "server": {"shared", "model"},
    "train": {"shared", "model", "sim"},
    "testing": {"shared", "model", "server"},
    "eval": {"shared", "sim", "model", "server", "client", "train", "testing"},
}
HEAVY = {"torch", "diffusers", "zenoh", "httpx", "fastapi"}


def _part(name: str) -> str | None:
    """The part (folder) an absolute module name of ours belongs to; ``occdiff`` for the glue modules."""
    parts = name.split(".")
    if parts[0] != "occdiff":
        return None
    return parts[1] if len(parts) > 1 and parts[1] in {*MAY_IMPORT, "bench"} else "occdiff"


def _module_level_imports(path: Path) -> set[str]:
    names: set[str] = set()
    for node in ast.parse(path.read_text(), filename=str(path)).body:
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
    return names


@pytest.mark.parametrize("part", sorted(MAY_IMPORT))
def test_no_part_imports_upward(part):
    used = {_part(n) for n in _imports(part)} - {None, part}
    bad = used - MAY_IMPORT[part]
    assert not bad, f"occdiff.{part} may import only {sorted(MAY_IMPORT[part])} of occdiff, found {sorted(bad)}"


def test_only_the_command_line_imports_bench():
    for part in MAY_IMPORT:
        assert "bench" not in {_part(n) for n in _imports(part)}, f"occdiff.{part} imports occdiff.bench"


def test_shared_imports_no_heavy_library():
    for path in (ROOT / "shared").rglob("*.py"):
        tops = {n.split(".")[0] for n in _module_level_imports(path)}
        assert not tops & HEAVY, f"{path.name} imports {sorted(tops & HEAVY)} at module level"
    # inside a function: zenoh only, and only where the one Zenoh config is built
    for path in (ROOT / "shared").rglob("*.py"):
        lazy = {n.split(".")[0] for n in _all_imports(path)} & HEAVY
        assert lazy <= ({"zenoh"} if path.name == "zenoh_config.py" else set()), f"{path.name} imports {sorted(lazy)}"


def test_client_and_sim_never_import_torch():
    for part in ("client", "sim"):
        assert "torch" not in {n.split(".")[0] for n in _imports(part)}, f"occdiff.{part} imports torch"


def test_import_client_never_imports_torch():
    code = ("import sys; import occdiff.client, occdiff.shared; "
            "print(*(m in sys.modules for m in ('torch', 'occdiff.server', 'occdiff.model', 'zenoh')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False", "False", "False"]


@pytest.mark.slow
def test_wheel_holds_only_namespaced_packages(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path), str(ROOT)], check=True, capture_output=True)
    wheel = next(tmp_path.glob("occdiff-*.whl"))
    tops = {name.split("/")[0] for name in zipfile.ZipFile(wheel).namelist()}
    assert "occdiff" in tops
    assert not tops & {*PACKAGE_DIRS.values(), "tests"} - {"occdiff"}, tops
    names = zipfile.ZipFile(wheel).namelist()
    for pkg in ("shared", "model", "server", "train", "client", "sim", "eval", "testing", "bench"):
        assert f"occdiff/{pkg}/__init__.py" in names


def test_cli_version_and_help(capsys):
    out = subprocess.run([sys.executable, "-m", "occdiff", "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.startswith("occdiff ")
    from occdiff.cli import main  # the same parser in this process: one interpreter start is enough

    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "COMMAND" in text and "info" in text


def test_the_folder_listing_matches_the_architecture_page():
    import re

    page = (ROOT / "docs" / "architecture.md").read_text()
    table = page.split("## Parts and folders", 1)[1].split("\n\n`tests/test_layout.py`", 1)[0]
    rows = [line.split("|")[1:4] for line in table.splitlines() if line.startswith("| `")]
    listed = {name.rstrip("/") for first, _, _ in rows for name in re.findall(r"`([^`]+)`", first)}
    tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    folders = {p.split("/")[0] for p in tracked if "/" in p and not p.startswith(".")}
    assert listed - {"compose.yaml"} == folders, (sorted(listed), sorted(folders))
    packages = {first.strip("` /"): pkg.strip("` ") for first, pkg, _ in rows if pkg.strip() != "—"}
    assert packages == {folder: name for name, folder in PACKAGE_DIRS.items()}
    for part in MAY_IMPORT:  # the page names the folder of each part the rules let it import
        assert f"`{part}/`" in table
