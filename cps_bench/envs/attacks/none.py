"""``attack=none``: no attack (the window is never active)."""

from __future__ import annotations

from cps_bench.config.registry import ATTACKS
from cps_bench.envs.attacks import AttackEffect


class NoAttack(AttackEffect):
    """Leaves the value alone; ``("attack", "active")`` stays false."""

    corrupts = False


ATTACKS.register("none", impl=NoAttack, order=0)
