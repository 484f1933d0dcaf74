"""Untrained models for tests and benchmarks: the same architecture and compute as a trained one."""

from __future__ import annotations

from pathlib import Path
from typing import Any

__all__ = ["save_untrained_model"]


def save_untrained_model(path: str | Path, *, preset: str = "tiny", model_id: str | None = None, seed: int = 0,
                         model_type: str = "unconditional", **card_fields: Any) -> Path:
    """A model folder at ``path`` with a ``preset`` U-Net of random weights (``torch.manual_seed(seed)``) and
    its card (``model_id``, default ``untrained-{preset}``; ``card_fields`` go on the card)."""
    import torch

    from occdiff.model.unet import build_unet, make_card, save_model

    torch.manual_seed(seed)
    card = make_card(model_id or f"untrained-{preset}", preset, model_type=model_type, **card_fields)
    return save_model(path, build_unet(preset, model_type=model_type), card)
