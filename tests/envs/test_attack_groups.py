"""Several scenarios in one env: the partition of the suite and what an attack group refuses.

That each group of such an env is exactly its scenario's own env is held by
``tests/evaluation/test_evaluate_seeds.py`` (every KPI and trajectory, bit for bit, for every
controller).
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from cps_bench.config.scenarios import scenario_config
from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.attacks import TARGETS, types_for
from cps_bench.evaluation.evaluate import scenario_batches


def test_the_paper_suite_runs_in_two_envs():
    cfg = load([])
    names = [*cfg.eval.scenarios, *cfg.eval.heldout]
    batches = scenario_batches(cfg, names)
    assert sorted(n for b in batches for n in b) == sorted(names)
    assert batches == [
        ["none", "drift", "noise", "dos", "fdi", "fdi_strong", "drift_fast", "fdi_long", "replay"],
        ["drift_act", "noise_act", "dos_act", "fdi_act"],
    ]


def test_attack_groups_refuse_what_would_change_the_draws():
    cfg = load(["episode.steps=50"])
    attack = {n: scenario_config(cfg, n).attack for n in ("fdi", "noise", "dos_act", "drift")}
    with pytest.raises(ValueError, match="attack.target must be the same"):
        make_env(cfg, 2, seeds=[0, 1], attack_groups=[attack["fdi"], attack["dos_act"]])
    fixed = replace(attack["drift"], timing="fixed")
    with pytest.raises(ValueError, match="attack.timing must be the same"):
        make_env(cfg, 2, seeds=[0, 1], attack_groups=[attack["fdi"], fixed])
    with pytest.raises(ValueError, match="attack_groups needs seeds"):
        make_env(cfg, 2, attack_groups=[attack["fdi"]])
    # noise beside another type: it draws from its own stream, for every group
    env = make_env(cfg, 2, seeds=[0, 1], attack_groups=[attack["fdi"], attack["noise"]])
    assert env.batch_size[0] == 4


# every type, the one that draws every step (noise) included: each draws from its own stream
STEPWISE = [(n, t) for t in TARGETS for n in types_for(t) if n != "none"]


@pytest.mark.parametrize(("name", "target"), STEPWISE)
def test_a_type_that_draws_every_step_shares_an_env_draw_for_draw(name, target):
    """Every group of a shared env (that type between two others) is its own env, bit for bit."""
    cfg = load(["episode.steps=60", f"attack.target={target}", "attack.onset_min=0.3"])
    names, seeds, per = ["fdi", name, "drift"], [5, 6, 7], 3
    groups = [replace(cfg.attack, name=n) for n in names]
    shared = make_env(cfg, per, seeds=seeds, attack_groups=groups, controller=False, reward=False)
    own = [make_env(replace(cfg, attack=g), per, attacks=[g.name], seed=s, controller=False,
                    reward=False) for g, s in zip(groups, seeds)]  # fmt: skip
    td, tds = shared.reset(), [e.reset() for e in own]
    u = torch.linspace(-1.0, 1.0, per * len(seeds)).reshape(-1, 1)
    for _ in range(45):  # into and through the windows (random onsets in [0.3, 0.6])
        td.set("action", u)
        out, td = shared.step_and_maybe_reset(td)
        for j, e in enumerate(own):
            tds[j].set("action", u[j * per : (j + 1) * per])
            o, tds[j] = e.step_and_maybe_reset(tds[j])
            rows = slice(j * per, (j + 1) * per)
            for key in (("next", "y_meas"), ("next", "plant", "y"), ("next", "attack", "active")):
                assert torch.equal(out.get(key)[rows], o.get(key)), (names[j], key)
