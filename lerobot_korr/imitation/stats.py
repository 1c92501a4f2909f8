"""Normalization statistics with a floor on each MIN_MAX dimension's range.

LeRobot's MIN_MAX maps each dimension's [min, max] over the demos to [-1, 1]. A dimension that barely
varies in the demos (a standing leg's height, a tilt component of a part lying flat, the fixture's fixed
pose) then has a range of micrometres, and physics jitter or a disturbance at run time that moves it a
millimetre becomes an input of hundreds. A floor on the range keeps such dimensions near constant
instead: the range is widened about its centre to at least `floor`, and dimensions that vary more are
left as they are. The result is ordinary stats, saved with the policy's processors, so a LeRobot user
loads the policy unchanged.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from lerobot.configs.types import NormalizationMode, PolicyFeature


def floor_min_max_range(
    stats: Mapping[str, Mapping[str, Any]],
    features: Mapping[str, PolicyFeature],
    norm_map: Mapping[str, NormalizationMode],
    floor: float,
) -> dict[str, dict[str, Any]]:
    """A copy of `stats` in which every MIN_MAX feature's max - min is at least `floor` per dimension."""
    if floor < 0:
        raise ValueError(f"the MIN_MAX range floor must be >= 0, got {floor}")
    out = {key: dict(value) for key, value in stats.items()}
    if floor == 0:
        return out
    for key, feature in features.items():
        if norm_map.get(feature.type.value) != NormalizationMode.MIN_MAX:
            continue
        if key not in out or "min" not in out[key] or "max" not in out[key]:
            raise KeyError(f"dataset stats hold no min/max for {key!r}, which MIN_MAX normalizes")
        low = np.asarray(out[key]["min"], dtype=np.float64)
        high = np.asarray(out[key]["max"], dtype=np.float64)
        centre, half = (low + high) / 2, np.maximum((high - low) / 2, floor / 2)
        out[key]["min"] = (centre - half).astype(np.asarray(out[key]["min"]).dtype)
        out[key]["max"] = (centre + half).astype(np.asarray(out[key]["max"]).dtype)
    return out
