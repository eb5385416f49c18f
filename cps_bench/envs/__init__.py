"""The batched CPS environment's parts: plants, lossy channel, attacks, rewards.

The modules here do not import the controllers; the environment is assembled from them
(and from the configured controller wrapper) by :func:`cps_bench.controllers.assembly.make_env`.
Plants live in :mod:`cps_bench.envs.plants`, attack types in :mod:`cps_bench.envs.attacks`
and reward shapes in :mod:`cps_bench.envs.rewards`, one registered module each.
"""

from cps_bench.envs.draws import Draws

__all__ = ["Draws"]
