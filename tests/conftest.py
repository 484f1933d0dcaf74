"""Fixtures every test folder may use."""

from __future__ import annotations

import pytest


@pytest.fixture
def requires_cpu_bf16() -> None:
    """Skip, with the probe's reason, where this CPU cannot run the bfloat16 U-Net (e.g. AVX2-only CPUs, or
    ``OCCDIFF_CPU_BF16=0``)."""
    import torch

    from occdiff.model.devices import bf16_support

    ok, why = bf16_support(torch.device("cpu"))
    if not ok:
        pytest.skip(f"needs bfloat16 on the CPU: {why}")
