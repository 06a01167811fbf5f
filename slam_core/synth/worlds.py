"""World styles of the generator, by name (``SynthConfig.world``).

- ``city``: irregular blocks of varied buildings, parked cars and poles (``world_city``);
  the original generator's world, byte for byte.
- ``grid``: long regular blocks of continuous uniform facades, few poles or cars
  (``world_grid``): little structure along a street.
- ``suburb``: low sparse houses, trees, open lots, long stretches with one side of the
  street empty (``world_suburb``).
- ``mixed``: districts of the three side by side (``world_mixed``).
- ``lookalike``: a small lattice of identical blocks, so different intersections look
  the same (``world_lookalike``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from slam_core.synth.config import SynthConfig
from slam_core.synth.world import City
from slam_core.synth.world_city import build_city
from slam_core.synth.world_grid import GridStyle, build_grid_world
from slam_core.synth.world_lookalike import LookalikeStyle, build_lookalike
from slam_core.synth.world_mixed import MixedStyle, build_mixed
from slam_core.synth.world_suburb import SuburbStyle, build_suburb


def build_world(rng: np.random.Generator, config: SynthConfig) -> tuple[City, dict[str, Any]]:
    """The world of ``config.world`` drawn from ``rng``, and what describes it beyond the
    config (the style's sizes; for 'mixed' the style of each block column, west to
    east). The description is empty for 'city', whose sizes are all in the config."""
    if config.world == "city":
        return build_city(rng, config), {}
    if config.world == "grid":
        return build_grid_world(rng, config), {"style": GridStyle().to_json()}
    if config.world == "suburb":
        return build_suburb(rng, config), {"style": SuburbStyle().to_json()}
    if config.world == "lookalike":
        return build_lookalike(rng, config), {"style": LookalikeStyle().to_json()}
    city, columns = build_mixed(rng, config)
    return city, {
        "style": MixedStyle().to_json(),
        "district_styles": {"grid": GridStyle().to_json(), "suburb": SuburbStyle().to_json()},
        "column_styles": columns,
    }
