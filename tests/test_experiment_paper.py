"""The paper study's grid: seeds 0-4, 16 evaluation episodes, the SIMC PID among the baselines;
its axes are the registry's options (``${cps_bench.choices:...}``), expanded by the sweeper."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

import pytest
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.utils import instantiate

from cps_bench.config.base import RewardConfig
from cps_bench.config.registry import REWARDS
from cps_bench.config.schema import ConfigError, compose, load
from hydra_plugins.cps_bench_sweeper.grids import GridsSweeper, expand_grids
from tests.registered import unregister


def sweeper_jobs(overrides: list[str]) -> list[dict[str, str]]:
    """The jobs the ``grids`` sweeper generates for ``-m <overrides>``, without running any.

    As in a multirun: Hydra instantiates the sweeper from the composed ``hydra.sweeper``
    node and the sweeper splits the command line into jobs.
    """
    sweeper = instantiate(compose(overrides, return_hydra=True).hydra.sweeper)
    assert type(sweeper).__name__ == GridsSweeper.__name__  # Hydra loads its own copy
    parsed = OverridesParser.create().parse_overrides(overrides)
    (batch,) = sweeper.split_arguments(parsed, None)
    return [dict(o.split("=", 1) for o in job) for job in batch]


def _jobs() -> list[dict[str, str]]:
    return sweeper_jobs(["experiment=paper"])


def _runs() -> list[dict[str, str]]:
    """The paper grid's runs: each job is the seed set 0-4, one run per seed."""
    out = []
    for job in _jobs():
        assert job.pop("seeds") == "[0,1,2,3,4]" and "seed" not in job
        out += [{**job, "seed": str(s)} for s in range(5)]
    return out


def test_paper_grid_is_25_seed_sets():
    jobs = _jobs()
    # 16 trained, 4 + 1 baselines, 2 tuned constants, the clock canary, the oracle
    assert len(jobs) == 2 * 2 * 4 + 4 + 1 + 2 + 1 + 1
    assert {j["seeds"] for j in jobs} == {"[0,1,2,3,4]"}
    dcfg = compose(["experiment=paper", *(f"{k}={v}" for k, v in jobs[0].items())])
    assert list(dcfg.seeds) == [0, 1, 2, 3, 4]


def test_paper_grid_seeds_and_baselines():
    jobs = _runs()
    # 80 trained, 20 + 5 baselines, 10 tuned constants, 5 canaries, 5 oracles
    assert len(jobs) == 2 * 2 * 4 * 5 + 4 * 5 + 5 + 10 + 5 + 5
    assert Counter(j["seed"] for j in jobs) == {str(s): 25 for s in range(5)}
    oracle = [j for j in jobs if j.get("controller.oracle") == "True"]
    assert len(oracle) == 5 and all(
        j["controller"] == "mpc" and j["algo"] == "none" for j in oracle
    )
    assert load(["experiment=paper", *(f"{k}={v}" for k, v in oracle[0].items())]).controller.oracle
    simc = [j for j in jobs if j.get("controller.tuning") == "simc"]
    assert len(simc) == 5 and all(j["controller"] == "pid" and j["algo"] == "none" for j in simc)
    tuned = Counter(j["controller"] for j in jobs if j.get("controller.tuning") == "tuned")
    assert tuned == {"pid": 5, "mpc": 5}
    clock = [j for j in jobs if j.get("controller.tuning") == "clock"]
    assert len(clock) == 5 and all(j["controller"] == "mpc" and j["algo"] == "none" for j in clock)
    trained = Counter(
        (j["controller"], j["algo"], j["reward"]) for j in jobs if j["algo"] != "none"
    )
    assert len(trained) == 16 and set(trained.values()) == {5}
    assert {c for c, _, _ in trained} == {"pid", "mpc"} and {a for _, a, _ in trained} == {
        "ppo",
        "ddpg",
    }
    assert {r for _, _, r in trained} == {"exp", "pro", "lya", "lin"}
    fixed = Counter(j["controller"] for j in jobs if j["algo"] == "none")
    assert fixed == {"pid": 15, "mpc": 20, "adaptive": 5, "koopman": 5}


def test_paper_job_composes_with_16_episodes():
    job = next(j for j in _runs() if j.get("controller.tuning") == "simc")
    cfg = load(["experiment=paper", *(f"{k}={v}" for k, v in job.items())])
    assert cfg.controller.tuning == "simc" and cfg.eval.episodes == 16
    assert load(["experiment=paper"]).eval.episodes >= 16


@dataclass
class SquareRewardConfig(RewardConfig):
    name: str = "square"


def square_reward(e, e_prev, integ, integ_prev, cfg):
    return -e * e


@pytest.fixture
def square():
    REWARDS.register("square", schema=SquareRewardConfig, impl=square_reward, color="tab:pink")
    yield
    unregister(REWARDS, "square")


def test_a_registered_reward_joins_the_paper_grid(square):
    jobs = _runs()
    assert len(jobs) == 2 * 2 * 5 * 5 + 4 * 5 + 5 + 10 + 5 + 5  # every trained config gets it
    toy = [j for j in jobs if j.get("reward") == "square"]
    assert len(toy) == 2 * 2 * 5 and all(j["algo"] in ("ppo", "ddpg") for j in toy)
    assert Counter(j["controller"] for j in toy) == {"pid": 10, "mpc": 10}
    # the smoke grid and the command-line precheck's expansion read the same registry
    smoke = sweeper_jobs(["experiment=smoke"])
    assert sum(j.get("reward") == "square" for j in smoke) == 2 * 2  # sets of seeds 0-2
    assert {j["seeds"] for j in smoke} == {"[0,1,2]"}
    cfg = load(["experiment=paper", *(f"{k}={v}" for k, v in toy[0].items())])
    assert cfg.reward.name == "square"


def test_grid_values_resolve_through_the_registry():
    grid = {"reward": "${cps_bench.choices:reward}", "algo": "${cps_bench.choices:algo,trains}"}
    jobs = expand_grids(["seed=0"], [grid])
    assert len(jobs) == 4 * 2 and ["algo=ddpg", "reward=lin", "seed=0"] in map(sorted, jobs)
    with pytest.raises(ConfigError) as exc:
        expand_grids([], [{"controller": "${cps_bench.choices:controller,tunabel}"}])
    assert str(exc.value) == (
        "controller='${cps_bench.choices:controller,tunabel}' is not allowed: no registered "
        "controller has these flags; flags in use: tunable"
    )
    with pytest.raises(ConfigError, match="the kind is one of attack, reward, controller, algo"):
        expand_grids([], [{"reward": "${cps_bench.choices:rewards}"}])


def test_a_bad_grid_on_the_command_line_gets_the_one_line_error():
    from cps_bench.runner.cli import precheck

    base = ["-m", "hydra/sweeper=grids", "tracking.enabled=false"]
    bad_choice = "hydra.sweeper.grids=[{controller: nosuch, algo: none}]"
    assert precheck([*base, bad_choice], store=False) == (
        "controller=nosuch is not an option: one of " + ", ".join(sorted_controllers())
    )
    bad_value = "hydra.sweeper.grids=[{controller: pid, algo: none, eval.episodes: -3}]"
    assert precheck([*base, bad_value], store=False) == (
        "eval.episodes=-3 is not allowed: must be >= 1"
    )
    good = "hydra.sweeper.grids=[{controller: pid, algo: none, seed: '0,1'}]"
    assert precheck([*base, good], store=False) is None


def sorted_controllers() -> list[str]:
    from cps_bench.config.registry import CONTROLLERS

    return sorted(CONTROLLERS.names())


def test_paper_runs_its_baselines_first_or_reversed_its_longest_sets_first():
    """The grid is listed cheapest first (the fixed controllers, ..., RL-MPC with DDPG);
    ``hydra.sweeper.reverse=true`` launches it the other way round."""
    listed = _jobs()
    assert all(j["algo"] == "none" for j in listed[:6])
    assert [(j["controller"], j["algo"]) for j in listed[-4:]] == [("mpc", "ddpg")] * 4
    jobs = sweeper_jobs(["experiment=paper", "hydra.sweeper.reverse=true"])
    jobs = [{k: v for k, v in j.items() if k != "hydra.sweeper.reverse"} for j in jobs]
    assert jobs == listed[::-1]
    assert [(j["controller"], j["algo"]) for j in jobs[:4]] == [("mpc", "ddpg")] * 4


def test_reverse_without_grids_reverses_the_basic_sweep():
    hydra = compose(["hydra/sweeper=grids", "hydra.sweeper.reverse=true"], return_hydra=True)
    sweeper = instantiate(hydra.hydra.sweeper)
    (batch,) = sweeper.split_arguments(
        OverridesParser.create().parse_overrides(["seed=0,1,2"]), None
    )
    assert batch == [["seed=2"], ["seed=1"], ["seed=0"]]


@pytest.mark.slow
def test_jobs_the_precheck_composed_are_not_composed_again(monkeypatch):
    """``python -m cps_bench.run -m ...`` composes every job before Hydra starts; the grids
    sweeper hands Hydra's own pre-launch composition only the jobs it has not seen."""
    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper

    from cps_bench.config import schema as config
    from cps_bench.runner import cli

    monkeypatch.setattr(config, "PRECHECKED", set())
    composed = []
    monkeypatch.setattr(BasicSweeper, "validate_batch_is_legal", lambda s, b: composed.extend(b))
    sweeper = instantiate(compose(["experiment=paper"], return_hydra=True).hydra.sweeper)
    (batch,) = sweeper.split_arguments(
        OverridesParser.create().parse_overrides(["experiment=paper"]), None
    )
    sweeper.validate_batch_is_legal(batch)  # nothing prechecked: Hydra composes all 25
    assert composed == batch and len(batch) == 25
    assert cli.precheck(["-m", "experiment=paper"], store=False) is None
    assert {tuple(job) for job in batch} == config.PRECHECKED
    composed.clear()
    sweeper.validate_batch_is_legal(batch)
    assert composed == [] and sweeper.validated == 0
    other = [*batch[0][:-1], "seed=7"]
    sweeper.validate_batch_is_legal([*batch, other])
    assert composed == [other]
    # a job that sets a hydra key itself (a grid could) is left to Hydra's composition
    assert cli._hydra_keys([["seed=0", "hydra.job.chdir=false"]])
    assert cli._hydra_keys([["seed=0"], ["hydra/launcher=joblib"]])
    assert not cli._hydra_keys([["seed=0", "controller=pid"]])
