"""Batched CPS environment: LPV plant, lossy channel, attacks, controller wrappers, reward."""

from cps_bench.envs.attacks import ATTACK_IDS, Attack
from cps_bench.envs.channel import CPSChannel
from cps_bench.envs.draws import Draws
from cps_bench.envs.factory import make_env
from cps_bench.envs.plant import LPVPlant

__all__ = ["ATTACK_IDS", "Attack", "CPSChannel", "Draws", "LPVPlant", "make_env"]
