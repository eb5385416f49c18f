"""The first-order LPV plant (``plant=lpv``); kept here for imports of ``cps_bench.envs.plant``.

The plants are registered options in :mod:`cps_bench.envs.plants` (docs/plants.md).
"""

from cps_bench.envs.plants.lpv import LPVPlant, PlantConfig

__all__ = ["LPVPlant", "PlantConfig"]
