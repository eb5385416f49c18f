"""A toy attack and a toy reward, registered from inside the test, run everywhere.

Nothing outside this file knows them: they go through the config validation, ``make_env``,
the evaluation suite and the sweep report because every one of those reads the registry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch

from cps_bench.config.base import AttackParams, RewardConfig, check
from cps_bench.config.registry import ALGOS, ATTACKS, CONTROLLERS, REWARDS, choices
from cps_bench.config.schema import ConfigError, load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.attacks import AttackEffect
from cps_bench.evaluation.evaluate import evaluate, write_csvs
from cps_bench.report import build as report
from cps_bench.report import plots as rp
from tests.registered import unregister


@dataclass
class ToyParams(AttackParams):
    toy_offset: float = 0.25

    def __post_init__(self) -> None:
        check(self.toy_offset > 0, "attack.toy_offset", self.toy_offset, "must be > 0")


class ToyAttack(AttackEffect):
    """Adds ``toy_offset`` on its episodes inside the window."""

    def __init__(self, params: ToyParams, ctx):
        super().__init__(params, ctx)
        self.register_buffer("coef", torch.zeros(ctx.num_envs, dtype=self.dtype))

    def begin(self, mine, reset):
        self.coef = mine.to(self.dtype) * self.params.toy_offset

    def apply(self, out, *, value, k, k_a, k_b, window, at_start):
        return torch.where(window, out + self.coef, out)


@dataclass
class QuadRewardConfig(RewardConfig):
    name: str = "quad"
    c: float = 3.0


def quad_reward(e, e_prev, integ, integ_prev, cfg):
    return -cfg.c * e * e


@pytest.fixture
def toys():
    ATTACKS.register("toy", schema=ToyParams, impl=ToyAttack, order=5)
    REWARDS.register("quad", schema=QuadRewardConfig, impl=quad_reward, order=5, color="tab:pink")
    yield
    unregister(ATTACKS, "toy")
    unregister(REWARDS, "quad")


def test_the_choices_read_the_registry():
    assert ATTACKS.names() == (
        "none", "drift", "noise", "dos", "fdi", "replay", "stealthy", "covert"
    )  # fmt: skip
    assert ATTACKS.names(heldout=False) == ("none", "drift", "noise", "dos", "fdi")
    assert REWARDS.names() == ("exp", "pro", "lya", "lin")
    assert CONTROLLERS.names() == ("pid", "mpc", "adaptive", "koopman")
    assert CONTROLLERS.names(tunable=True) == ("pid", "mpc")
    assert ALGOS.names(trains=True) == ("ppo", "ddpg")
    assert choices("controller", "tunable") == "pid,mpc"
    assert load([]).train.attacks == list(ATTACKS.names(heldout=False))


def test_unknown_names_fail_with_the_registered_choices():
    with pytest.raises(ConfigError) as exc:
        load(["train.attacks=[none,toy]"])
    assert str(exc.value) == (
        "train.attacks='toy' is not allowed: one of none, drift, noise, dos, fdi, replay, "
        "stealthy, covert"
    )


def test_toy_attack_and_reward_through_config_env_and_report(toys, tmp_path):
    # config validation: the toy's own field and check, the new choices
    cfg = load(["attack.name=toy", "attack.toy_offset=0.5", "train.attacks=[none,toy]"])
    assert cfg.attack.toy_offset == 0.5 and cfg.train.attacks == ["none", "toy"]
    assert ATTACKS.names()[1] == "toy"  # order=5: after none, before drift
    with pytest.raises(
        ConfigError, match=r"^attack\.toy_offset=-1\.0 is not allowed: must be > 0$"
    ):
        load(["attack.toy_offset=-1"])
    with pytest.raises(ConfigError, match=r"^reward\.name='quad' is not allowed: select"):
        load(["reward=lya", "reward.name=quad"])  # a lya node named quad

    # make_env: the toy offset appears exactly inside the window, flagged with its id
    base = ["channel=ideal", "episode.steps=20", "attack.timing=fixed", "eval.heldout=[]"]
    base += ["attack.start=0.5", "attack.end=0.7"]
    clean = make_env(load([*base, "attack.name=none"]), 2, controller=False, reward=False)
    toy = make_env(
        load([*base, "attack.name=toy", "attack.toy_offset=0.5"]), 2, controller=False, reward=False
    )
    u = torch.ones(2, 1)
    td0, td1 = clean.reset(), toy.reset()
    diffs, ids = [], []
    for _ in range(20):
        td0 = clean.step(td0.set("action", u))["next"]
        td1 = toy.step(td1.set("action", u))["next"]
        diffs.append(float((td1["y_meas"] - td0["y_meas"])[0]))
        ids.append(bool(td1["attack", "active"][0]))
        assert int(td1["attack", "id"][0]) == ATTACKS.index("toy") == 1
    k = np.arange(1, 21)  # step index of each observation
    inside = (k >= 10) & (k < 14)
    np.testing.assert_allclose(diffs, np.where(inside, 0.5, 0.0), atol=1e-6)
    assert ids == list(inside)

    # the reward transform uses the toy reward: -c e² on the measured error
    rcfg = load([*base, "reward=quad", "reward.c=2.0"])  # an option without a yaml file
    assert rcfg.reward == QuadRewardConfig(c=2.0)
    env = make_env(rcfg, 2)
    td = env.reset()
    out = env.step(td.set("action", torch.zeros(2, 3)))["next"]
    e = out["ref", "r"] - out["y_meas"]
    u_k = out["controller", "u"]
    # -c e² - effort (du_penalty=square: β Δu² + γ u², u_{-1} = 0) - cost e² (cost=10)
    want = -2.0 * e * e - (0.1 * u_k * u_k + 1e-3 * u_k * u_k) - 10.0 * e * e
    torch.testing.assert_close(out["reward"].squeeze(-1), want)

    # evaluation suite and sweep report: the toy scenario and reward in the registry's order
    for reward in ("exp", "quad"):
        job = tmp_path / "sweep" / f"pid_ppo_{reward}"
        over = [*base, "eval.episodes=2", "eval.scenarios=[none,drift,toy]", "kpi.pre_window=0.5"]
        over += ["kpi.post_delay=0.1", "eval.timing_steps=5"]
        ev = evaluate(load(over))
        write_csvs(ev, job / "eval")
        (job / ".hydra").mkdir(parents=True)
        (job / ".hydra" / "config.yaml").write_text(
            f"seed: 0\ncontroller: {{name: pid}}\nalgo: {{name: ppo}}\nreward: {{name: {reward}}}\n"
        )
    configs = report.group_jobs(report.load_job(d) for d in report.find_job_dirs(tmp_path))
    assert [c.reward for c in configs] == ["quad", "exp"]  # quad registered with order=5
    assert report.scenarios_of(configs) == ["all", "none", "toy", "drift"]
    assert rp._color("quad", 0) == "tab:pink"
    res = report.build_report(tmp_path / "sweep", n_boot=20)
    assert res.configurations == ["pid/ppo/quad", "pid/ppo/exp"]
    md = (res.out_dir / "kpis.md").read_text()
    assert "toy" in md and "pid/ppo/quad" in md
