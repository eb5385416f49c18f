"""Several scenarios in one env: the partition of the suite and what an attack group refuses.

That each group of such an env is exactly its scenario's own env is held by
``tests/test_evaluate_seeds.py`` (every KPI and trajectory, bit for bit, for every controller).
"""

from __future__ import annotations

from dataclasses import replace

import pytest

from cps_bench.assembly import make_env
from cps_bench.config import load
from cps_bench.evaluate import scenario_batches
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
