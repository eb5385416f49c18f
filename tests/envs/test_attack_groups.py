"""Several scenarios in one env: the partition of the suite and what an attack group refuses.

That each group of such an env is exactly its scenario's own env is held by
``tests/test_evaluate_seeds.py`` (every KPI and trajectory, bit for bit, for every controller).
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from cps_bench.assembly import make_env
from cps_bench.config import load
from cps_bench.envs.draws import Draws
from cps_bench.evaluate import scenario_batches
from cps_bench.registry import ATTACKS
from cps_bench.scenarios import scenario_config


def test_the_paper_suite_runs_in_four_envs():
    cfg = load([])
    names = [*cfg.eval.scenarios, *cfg.eval.heldout]
    batches = scenario_batches(cfg, names)
    assert sorted(n for b in batches for n in b) == sorted(names)
    assert batches == [
        ["none", "drift", "dos", "fdi", "fdi_strong", "drift_fast", "fdi_long", "replay"],
        ["noise"],
        ["drift_act", "dos_act", "fdi_act"],
        ["noise_act"],
    ]


def test_attack_groups_refuse_what_would_change_the_draws():
    cfg = load(["episode.steps=50"])
    attack = {n: scenario_config(cfg, n).attack for n in ("fdi", "noise", "dos_act", "drift")}
    with pytest.raises(ValueError, match=r"\['noise'\] draw every step"):
        make_env(cfg, 2, seeds=[0, 1], attack_groups=[attack["fdi"], attack["noise"]])
    with pytest.raises(ValueError, match="attack.target must be the same"):
        make_env(cfg, 2, seeds=[0, 1], attack_groups=[attack["fdi"], attack["dos_act"]])
    fixed = replace(attack["drift"], timing="fixed")
    with pytest.raises(ValueError, match="attack.timing must be the same"):
        make_env(cfg, 2, seeds=[0, 1], attack_groups=[attack["fdi"], fixed])
    with pytest.raises(ValueError, match="attack_groups needs seeds"):
        make_env(cfg, 2, attack_groups=[attack["fdi"]])
    # two noise groups may share an env: both draw every step
    env = make_env(cfg, 2, seeds=[0, 1], attack_groups=[attack["noise"], attack["noise"]])
    assert env.batch_size[0] == 4


class CountingDraws(Draws):
    """Draws that record the name of every call."""

    def __init__(self, seed: int):
        super().__init__(seed)
        self.names: list[str] = []

    def uniform(self, name, shape):
        self.names.append(name)
        return super().uniform(name, shape)

    def normal(self, name, shape):
        self.names.append(name)
        return super().normal(name, shape)

    def integers(self, name, high, shape):
        self.names.append(name)
        return super().integers(name, high, shape)


@pytest.mark.parametrize("target", ["sensor", "actuator"])
@pytest.mark.parametrize("name", ATTACKS.names())
def test_draws_per_step_says_which_types_draw_on_a_step(name, target):
    """The grouping of scenarios relies on the flag: a type that draws on a step must say so."""
    cfg = load(["episode.steps=60", f"attack.target={target}", "attack.timing=fixed",
                "attack.start=0.5", "attack.end=0.8"])  # fmt: skip
    draws = CountingDraws(0)
    env = make_env(cfg, 3, attacks=[name], draws=draws, controller=False, reward=False)
    td = env.reset()
    draws.names.clear()
    for _ in range(40):  # steps 1-40: into the window [30, 48)
        td.set("action", torch.zeros(env.action_spec.shape))
        _, td = env.step_and_maybe_reset(td)
    on_step = {n for n in draws.names if n.startswith("attack.")}
    assert bool(on_step) == ATTACKS[name].impl.draws_per_step, (name, on_step)
