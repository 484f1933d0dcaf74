"""occdiff.client's top level: the main API importable from it, lazily."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys

import pytest

import occdiff.client
from occdiff.shared import errors

MAIN_API = ("OccupancyMap", "PredictionClient", "ClientConfig", "RobotLoop")


def _fresh(code: str) -> str:
    """Run ``code`` in a fresh interpreter; returns its stdout."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout


def test_main_api_and_every_error_import_from_the_top_level():
    for name in MAIN_API:
        assert name in occdiff.client.__all__
    assert sorted(occdiff.client.__all__) == sorted(occdiff.client._HOMES)
    public_errors = set(errors.__all__) - {"error_for_code"}
    assert public_errors <= set(occdiff.client.__all__)
    for name in occdiff.client.__all__:
        value = getattr(occdiff.client, name)
        home = importlib.import_module(occdiff.client._HOMES[name])
        assert value is getattr(home, name), name
    from occdiff.client import OccupancyMap, TransportError  # noqa: F401  (the from-import form works)
    assert set(occdiff.client.__all__) <= set(dir(occdiff.client))


def test_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        occdiff.client.Nope  # noqa: B018
    with pytest.raises(ImportError):
        exec("from occdiff.client import Nope", {})


def test_bare_import_loads_only_the_standard_library():
    # the sound bound: nothing beyond the standard library and occdiff's own two package modules
    code = ("import sys; before = set(sys.modules); import occdiff.client; "
            "import json; print(json.dumps(sorted(set(sys.modules) - before)))")
    new = json.loads(_fresh(code))
    foreign = sorted(m for m in new if m.split(".")[0] not in sys.stdlib_module_names)
    assert foreign == ["occdiff", "occdiff.client"], foreign


def test_bare_import_time():
    # -X importtime reports microseconds per module; the package's line counts everything its import
    # ran (the parent ``occdiff`` included), which stays far below what numpy, httpx or
    # importlib.metadata alone costs
    err = subprocess.run([sys.executable, "-X", "importtime", "-c", "import occdiff.client"],
                         capture_output=True, text=True, check=True).stderr
    line = next(ln for ln in err.splitlines() if ln.rstrip().endswith("| occdiff.client"))
    cumulative_us = int(line.split("|")[1])
    assert cumulative_us < 50_000, err


def test_names_bring_only_what_they_need():
    code = ("import sys; from occdiff.client import OccupancyMap, RobotLoop, TransportError; "
            "import json; print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    loaded = set(json.loads(_fresh(code)))
    assert not loaded & {"torch", "zenoh", "httpx", "scipy", "numba"}, loaded & {"torch", "zenoh", "httpx",
                                                                                    "scipy", "numba"}
    code = ("import sys; from occdiff.client import PredictionClient, ClientConfig; "
            "import json; print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    loaded = set(json.loads(_fresh(code)))
    assert "httpx" in loaded
    assert not loaded & {"torch", "zenoh"}, loaded & {"torch", "zenoh"}
