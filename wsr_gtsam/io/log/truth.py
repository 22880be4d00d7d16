"""The ground-truth metadata record of a simulated log, both ways (format: see the package)."""

from __future__ import annotations

import json
import math

from wsr_gtsam.errors import LogError
from wsr_gtsam.records import WindowTruth

GROUND_TRUTH_METADATA = "wsr.ground_truth"
_TRUTH_FORMAT = "wsr.ground_truth/1"


def truth_metadata(truth: WindowTruth) -> dict[str, str]:
    """The ``wsr.ground_truth`` metadata map of a window truth (module docstring)."""
    return {
        "format": _TRUTH_FORMAT,
        "corners": json.dumps([[float(x), float(y)] for x, y in truth.corners]),
        "frame_height_m": json.dumps(float(truth.frame_height_m)),
        "extra": json.dumps({str(k): str(v) for k, v in truth.extra.items()}, sort_keys=True),
    }


def _truth_from_metadata(name: str, meta: dict[str, str]) -> WindowTruth:
    try:
        if meta.get("format", _TRUTH_FORMAT) != _TRUTH_FORMAT:
            raise ValueError(f"unknown format {meta['format']!r}")
        corners = json.loads(meta["corners"])
        c = tuple((float(x), float(y)) for x, y in corners)
        if len(c) < 3 or not all(math.isfinite(v) for xy in c for v in xy):
            raise ValueError("corners must be at least 3 finite [x, y] pairs")
        height = float(json.loads(meta.get("frame_height_m", "0.03")))
        extra = json.loads(meta.get("extra", "{}"))
        if not isinstance(extra, dict):
            raise ValueError("extra must be a JSON object")
    except (KeyError, ValueError, TypeError) as e:
        raise LogError(f"{name}: bad {GROUND_TRUTH_METADATA} metadata: {e}") from None
    return WindowTruth(
        corners=c, frame_height_m=height, extra={str(k): str(v) for k, v in extra.items()}
    )
