"""Fixtures every test folder may use."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A model folder with an untrained ``tiny`` U-Net (seed 0), model id ``tiny-test``; needs torch."""
    pytest.importorskip("torch")
    from occdiff.testing import save_untrained_model

    return save_untrained_model(tmp_path_factory.mktemp("models") / "tiny", model_id="tiny-test")


@pytest.fixture(scope="session")
def zenoh_no_delay(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A Zenoh config file that only turns off a router's startup scouting delay (``zenoh.open`` of a
    listen-only router returns at once instead of after 500 ms)."""
    from occdiff.testing import no_start_delay_file

    return no_start_delay_file(tmp_path_factory.mktemp("zenoh"))


@pytest.fixture
def requires_cpu_bf16() -> None:
    """Skip, with the probe's reason, where this CPU cannot run the bfloat16 U-Net (e.g. AVX2-only CPUs, or
    ``OCCDIFF_CPU_BF16=0``)."""
    import torch

    from occdiff.model.devices import bf16_support

    ok, why = bf16_support(torch.device("cpu"))
    if not ok:
        pytest.skip(f"needs bfloat16 on the CPU: {why}")
