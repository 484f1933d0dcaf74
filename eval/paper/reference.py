"""The paper's own numbers (sections IV-V) and the prototype's, to print beside ours.

The paper: "Online Diffusion-Based 3D Occupancy Prediction at the Frontier with Probabilistic Map
Reconciliation".

Nothing here is measured by occdiff: these are constants transcribed from the paper's Table I,
Table II, Fig. 7 (the tikz bars of its two IoU probability mass functions) and text, and the
measurements of the authors' prototype in docs/architecture.md ("Wire protocol v1").
:mod:`occdiff.eval.paper.report` prints them in the column "paper" beside the columns this machine measured.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "FIG7_PMF",
    "PAPER_GPU",
    "PROTOTYPE_TRANSPORT",
    "TABLE_I",
    "TABLE_II",
    "UNKNOWN_SHARE",
    "fc_gain_pmm_over_osmm",
]

PAPER_GPU = "NVIDIA RTX 4070 Ti Super"

# Table I: inference time and model size, 30 diffusion steps, on PAPER_GPU.
TABLE_I: dict[str, dict[str, Any]] = {
    "conditional (SceneSense, RGB-D backbone)": {
        "params": 141_125_261, "step_s": 0.03707, "inference_s": 1.11, "backbone_s": 0.55099, "end_to_end_s": 1.66},
    "unconditional (the paper's model)": {
        "params": 101_144_845, "step_s": 0.0147, "inference_s": 0.4437, "backbone_s": None, "end_to_end_s": 0.4437},
}

# the authors' Flask prototype sends numpy arrays as JSON strings; occdiff's wire format beside it
PROTOTYPE_TRANSPORT: dict[str, Any] = {
    "prototype_json_encode_s": 0.453, "prototype_json_bytes": 581_000,
    "msgpack_roundtrip_s": 0.00008, "msgpack_bytes": 23_600,
    "source": "docs/architecture.md, 'Wire protocol v1' (throwaway scripts on a 2-core x86-64 CPU)",
}

# Table II: FID and KID x 1000 of the local occupancy grids (real robot, two environments).
TABLE_II: dict[str, dict[str, dict[str, float]]] = {
    "env1": {
        "BL-RC": {"fid": 36.0, "kid_x1000": 16.4}, "SS-RC-OSMM": {"fid": 26.3, "kid_x1000": 7.7},
        "SS-RC-PMM": {"fid": 29.2, "kid_x1000": 10.4}, "BL-FC": {"fid": 116.9, "kid_x1000": 81.6},
        "SS-FC-OSMM": {"fid": 104.2, "kid_x1000": 66.3}, "SS-FC-PMM": {"fid": 30.1, "kid_x1000": 10.3},
    },
    "env2": {
        "BL-RC": {"fid": 30.3, "kid_x1000": 16.3}, "SS-RC-OSMM": {"fid": 20.8, "kid_x1000": 10.1},
        "SS-RC-PMM": {"fid": 21.0, "kid_x1000": 9.1}, "BL-FC": {"fid": 150.6, "kid_x1000": 118.8},
        "SS-FC-OSMM": {"fid": 133.4, "kid_x1000": 104.4}, "SS-FC-PMM": {"fid": 34.5, "kid_x1000": 9.0},
    },
}

# Section V: unknown voxels of the target cube, share of all its voxels, environment 2.
UNKNOWN_SHARE: dict[str, float] = {"rc": 0.5918, "fc": 0.7079}

# Fig. 7 (environment 2): IoU of each prediction against every other one of the run, histogram bars
# (20 equal bins between the first and last edge; probabilities sum to 1).
FIG7_PMF: dict[str, dict[str, list[float]]] = {
    "rc": {
        "edges": [0.088761, 0.126723, 0.164685, 0.202647, 0.240609, 0.278572, 0.316534, 0.354496, 0.392458,
                  0.43042, 0.468382, 0.506344, 0.544306, 0.582268, 0.62023, 0.658193, 0.696155, 0.734117,
                  0.772079, 0.810041, 0.848003],
        "probability": [0.008791, 0.048596, 0.140171, 0.271306, 0.264713, 0.1558, 0.05812, 0.014652, 0.005372,
                        0.003663, 0.008547, 0.004884, 0.003907, 0.003175, 0.002686, 0.001465, 0.002442,
                        0.000733, 0.0, 0.000977],
    },
    "fc": {
        "edges": [0.004772, 0.054534, 0.104295, 0.154056, 0.203818, 0.253579, 0.303341, 0.353102, 0.402863,
                  0.452625, 0.502386, 0.552148, 0.601909, 0.65167, 0.701432, 0.751193, 0.800954, 0.850716,
                  0.900477, 0.950239, 1.0],
        "probability": [0.289768, 0.301158, 0.203883, 0.097461, 0.028753, 0.016804, 0.003174, 0.002614, 0.000934,
                        0.002054, 0.002987, 0.001867, 0.000373, 0.00168, 0.001494, 0.003734, 0.003921,
                        0.008962, 0.012509, 0.01587],
    },
}


def fc_gain_pmm_over_osmm() -> dict[str, dict[str, float]]:
    """The paper's frontier-centric gain of PMM over OSMM: relative reduction of FID and KID per
    environment, ``(OSMM - PMM) / OSMM`` (env1 FID: (104.2 - 30.1) / 104.2 = 71%, the brief's "71%")."""
    out: dict[str, dict[str, float]] = {}
    for env, rows in TABLE_II.items():
        osmm, pmm = rows["SS-FC-OSMM"], rows["SS-FC-PMM"]
        out[env] = {m: (osmm[m] - pmm[m]) / osmm[m] for m in ("fid", "kid_x1000")}
    return out
