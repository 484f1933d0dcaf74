"""The layout rules of docs/architecture.md: packaging mapping, import directions, a light client."""

from __future__ import annotations

import ast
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


def _imports(folder: str) -> set[str]:
    """Every module name imported anywhere under ``folder`` (absolute imports only)."""
    names: set[str] = set()
    for path in (ROOT / folder).rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names.add(node.module)
    return names


def _ours(names: set[str], pkg: str) -> set[str]:
    return {n for n in names if n == pkg or n.startswith(pkg + ".")}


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


def test_shared_imports_nothing_of_ours():
    names = _imports("shared")
    bad = {n for n in names if n.startswith("occdiff.") and not n.startswith("occdiff.shared")}
    assert not bad, f"occdiff.shared must import only itself, found {sorted(bad)}"
    assert not ({"torch", "diffusers", "zenoh", "httpx", "fastapi"} & {n.split(".")[0] for n in names})


def test_client_and_server_never_import_each_other():
    assert not _ours(_imports("client"), "occdiff.server"), "client imports server"
    assert not _ours(_imports("server"), "occdiff.client"), "server imports client"
    assert "torch" not in {n.split(".")[0] for n in _imports("client")}, "client imports torch"


def test_sim_imports_only_shared():
    names = _imports("sim")
    bad = {n for n in names if n.startswith("occdiff.") and not n.startswith(("occdiff.shared", "occdiff.sim"))}
    assert not bad, f"occdiff.sim may import only occdiff.shared, found {sorted(bad)}"
    assert "torch" not in {n.split(".")[0] for n in names}


def test_import_client_never_imports_torch():
    code = "import sys; import occdiff.client; print('torch' in sys.modules, 'occdiff.server' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out == ["False", "False"]


@pytest.mark.slow
def test_wheel_holds_only_namespaced_packages(tmp_path):
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path), str(ROOT)], check=True, capture_output=True)
    wheel = next(tmp_path.glob("occdiff-*.whl"))
    tops = {name.split("/")[0] for name in zipfile.ZipFile(wheel).namelist()}
    assert "occdiff" in tops
    assert not tops & {"server", "client", "shared", "sim", "eval", "tests"}, tops
    names = zipfile.ZipFile(wheel).namelist()
    for pkg in ("shared", "server", "client", "sim", "eval"):
        assert f"occdiff/{pkg}/__init__.py" in names


def test_cli_version_and_help():
    out = subprocess.run([sys.executable, "-m", "occdiff", "--version"], capture_output=True, text=True, check=True)
    assert out.stdout.startswith("occdiff ")
    out = subprocess.run([sys.executable, "-m", "occdiff", "--help"], capture_output=True, text=True, check=True)
    assert "COMMAND" in out.stdout and "info" in out.stdout
