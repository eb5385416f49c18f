"""The extension contract: an attack type, a disturbance kind, a reward shape and a plant, each
one module and one option file outside the package, and nothing else edited.

The fixture writes the four into a temporary directory (the yaml files under ``conf/``, on
Hydra's search path), imports the modules (they register themselves) and takes them out of
the registries afterwards. The tests run them through the config validation, ``make_env``,
the evaluation (the attack as a scenario and on the magnitude ladder, the disturbance on), a
smoke training with the reward, and the report and the paper's claims (docs/extending.md,
"All four at once").

The attack is a copy of the built-in ``drift`` under another name, with the same field names
(``rate``, ``rate_range``): its parameters live in their own node ``attack.ramp.``, and with
the same parameters it corrupts the measurement exactly as ``drift`` does.
"""

from __future__ import annotations

import importlib.util
import math
import pickle
import sys
from pathlib import Path

import pytest
import torch

from cps_bench.config.registry import ATTACKS, DISTURBANCES, PLANTS, REWARDS
from cps_bench.config.schema import ConfigError, load
from cps_bench.controllers.assembly import make_env
from cps_bench.evaluation.evaluate import evaluate
from cps_bench.report import build as report
from cps_bench.report import claims as report_claims
from tests.registered import unregister

# the option files sit outside conf/, so each option is in the ConfigStore too (Hydra's notice)
pytestmark = pytest.mark.filterwarnings("ignore:(?s).*is validated against ConfigStore")

# --------------------------------------------------------------------------- the four modules

RAMP = '''
"""attack=ramp: drift under another name (a bias growing linearly inside the window)."""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from cps_bench.envs.attacks import AttackEffect
from cps_bench.config.registry import ATTACKS
from cps_bench.config.base import AttackParams, finite, value_range


@dataclass
class RampParams(AttackParams):
    rate: float = 0.1  # the same field names as drift's: the node attack.ramp holds them
    rate_range: list[float] = field(default_factory=lambda: [0.05, 0.2])

    def __post_init__(self) -> None:
        finite("attack.rate", self.rate)
        value_range("attack.rate_range", self.rate_range)


class Ramp(AttackEffect):
    def __init__(self, params: RampParams, ctx):
        super().__init__(params, ctx)
        self.register_buffer(
            "rate", torch.full((ctx.num_envs,), float(params.rate), dtype=torch.float64)
        )
        self.register_buffer("coef", torch.zeros(ctx.num_envs, dtype=self.dtype))

    def draw(self, reset):
        new = self.uniform("rate", self.params.rate_range)
        self.rate = new if reset is None else torch.where(reset, new, self.rate)

    def begin(self, mine, reset):
        self.coef = (mine * (self.rate * self.ctx.Ts)).to(self.dtype)

    def apply(self, out, *, value, k, k_a, k_b, window, at_start):
        return torch.where(window, out + self.coef * (k - k_a).to(out.dtype), out)


ATTACKS.register("ramp", schema=RampParams, impl=Ramp, order=90, magnitude="rate")
'''

GUST = '''
"""disturbance.kinds=[gust]: a sinusoidal load of random phase over the whole episode."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from cps_bench.envs.disturbances import DisturbanceKind
from cps_bench.config.registry import DISTURBANCES
from cps_bench.config.base import check, finite


@dataclass
class GustParams:
    amp: float = 0.2  # output units
    period: float = 8.0  # seconds

    def __post_init__(self) -> None:
        finite("disturbance.gust.amp", self.amp)
        check(self.amp >= 0, "disturbance.gust.amp", self.amp, "must be >= 0")
        check(self.period > 0, "disturbance.gust.period", self.period, "must be > 0 (seconds)")


class Gust(DisturbanceKind):
    def table(self) -> torch.Tensor:
        p, B, N = self.params, self.num_envs, self.n_steps
        phase = 2.0 * math.pi * self.uniform("phase", (B, 1))
        t = torch.arange(N + 1, dtype=torch.float64) * self.Ts
        return p.amp * torch.sin(2.0 * math.pi * t / p.period + phase)


DISTURBANCES.register("gust", schema=GustParams, impl=Gust, order=90)
'''

HUBER = '''
"""reward=huber: r_perf = -huber_delta(e), quadratic near the reference, linear beyond."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from cps_bench.config.registry import REWARDS
from cps_bench.config.base import RewardConfig, check


@dataclass
class HuberRewardConfig(RewardConfig):
    name: str = "huber"
    delta: float = 0.5

    def __post_init__(self) -> None:
        super().__post_init__()
        check(self.delta > 0, "reward.delta", self.delta, "must be > 0")


def huber_reward(e, e_prev, integ, integ_prev, cfg: HuberRewardConfig) -> torch.Tensor:
    a = e.abs()
    return -torch.where(a <= cfg.delta, 0.5 * a * a, cfg.delta * (a - 0.5 * cfg.delta))


REWARDS.register("huber", schema=HuberRewardConfig, impl=huber_reward, order=90)
'''

LEAK = '''
"""plant=leak: a leaky integrator, x+ = a x + (1 - a) K u, the leak a drawn per episode."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from cps_bench.envs.plants import LinearModel, Plant, SIMCModel
from cps_bench.envs.state import register_state
from cps_bench.config.registry import PLANTS
from cps_bench.config.base import PlantParams, check


@dataclass
class LeakConfig(PlantParams):
    name: str = "leak"
    Ts: float = 0.1
    K: float = 1.2  # static gain
    leak_mean: float = 0.95
    leak_std: float = 0.02  # a ~ U[leak_mean - leak_std, leak_mean + leak_std]
    u_min: float = 0.0
    u_max: float = 10.0

    def __post_init__(self) -> None:
        self.check_common("K", "leak_mean", "leak_std")
        check(self.K > 0, "plant.K", self.K, "must be > 0")
        check(self.leak_std >= 0, "plant.leak_std", self.leak_std, "must be >= 0")
        check(
            0 < self.leak_mean - self.leak_std and self.leak_mean + self.leak_std < 1,
            "plant.leak_mean",
            self.leak_mean,
            "plant.leak_mean -+ plant.leak_std must be in (0, 1)",
        )


class LeakPlant(Plant):
    def __init__(self, plant: LeakConfig, episode, **kwargs):
        super().__init__(plant, episode, **kwargs)
        B, dt = self.num_envs, self.dtype
        self.st = register_state(
            self,
            x=torch.zeros(B, dtype=dt),
            k=torch.zeros(B, dtype=torch.int64),
            a=torch.full((B,), plant.leak_mean, dtype=dt),
        )
        self._make_spec()

    @classmethod
    def nominal_model(cls, cfg: LeakConfig) -> LinearModel:
        a = cfg.leak_mean
        return LinearModel([[a]], [[(1.0 - a) * cfg.K]], [[1.0]], Ts=cfg.Ts)

    @classmethod
    def simc_model(cls, cfg: LeakConfig) -> SIMCModel:
        return SIMCModel(cfg.K, -cfg.Ts / math.log(cfg.leak_mean))

    def true_model(self) -> dict[str, torch.Tensor]:
        B, a = self.num_envs, self.st.a.to(torch.float64)
        z = torch.zeros(B, dtype=torch.float64)
        return {
            "A": a.reshape(B, 1, 1),
            "B": ((1.0 - a) * self.cfg.K).reshape(B, 1, 1),
            "C": torch.ones(B, 1, 1, dtype=torch.float64),
            "x_op": z.reshape(B, 1),
            "u_op": z,
            "y_op": z.clone(),
        }

    def draw_episodes(self, mask: torch.Tensor) -> None:
        B, cfg, st = self.num_envs, self.cfg, self.st
        xi = 2.0 * self.draws.uniform("plant.xi", (B,)) - 1.0
        st.a = torch.where(mask, cfg.leak_mean + cfg.leak_std * xi, st.a)
        st.x = torch.where(mask, 0.0, st.x)

    def advance(self, u: torch.Tensor) -> None:
        st = self.st
        st.x = st.a * st.x + (1.0 - st.a) * self.cfg.K * u

    def output(self) -> torch.Tensor:
        return self.st.x

    def time_constant(self) -> torch.Tensor:
        return -self.cfg.Ts / torch.log(self.st.a)


PLANTS.register("leak", schema=LeakConfig, impl=LeakPlant, order=90)
'''

# one option file per component: conf/<group>/<name>.yaml
YAMLS = {
    "attack/ramp.yaml": "defaults:\n  - attack_schema\n  - _self_\nname: ramp\n",
    "disturbance/gust.yaml": (
        "defaults:\n  - disturbance_schema\n  - _self_\nname: gust\nkinds: [step, gust]\n"
    ),
    "reward/huber.yaml": "defaults:\n  - huber_schema\n  - _self_\n",
    "plant/leak.yaml": "defaults:\n  - leak_schema\n  - _self_\n",
}
MODULES = {"ramp": RAMP, "gust": GUST, "huber": HUBER, "leak": LEAK}
REGISTRIES = {"ramp": ATTACKS, "gust": DISTURBANCES, "huber": REWARDS, "leak": PLANTS}
TOYS = ["plant=leak", "reward=huber", "disturbance=gust"]
CHEAP = ["episode.steps=100", "eval.episodes=2", "eval.heldout=[]", "eval.timing_steps=5"]


@pytest.fixture(scope="module")
def ext(tmp_path_factory):
    """The four modules imported from files, their yaml on the search path; all removed
    afterwards, and the registries are as before."""
    before = {n: reg.names() for n, reg in REGISTRIES.items()}
    tmp = tmp_path_factory.mktemp("extension")
    for rel, text in YAMLS.items():
        (tmp / "conf" / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp / "conf" / rel).write_text(text)
    mods = {}
    for name, code in MODULES.items():
        (tmp / f"{name}.py").write_text(code)
        spec = importlib.util.spec_from_file_location(f"ext_{name}", tmp / f"{name}.py")
        mods[name] = sys.modules[spec.name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mods[name])
    yield mods, f"hydra.searchpath=[file://{tmp / 'conf'}]"
    for name, reg in REGISTRIES.items():
        unregister(reg, name)
        del sys.modules[f"ext_{name}"]
    assert {n: reg.names() for n, reg in REGISTRIES.items()} == before
    cfg = load()
    assert "ramp" not in type(cfg.attack).nested and not hasattr(cfg.attack, "ramp")
    assert not hasattr(cfg.disturbance, "gust")


def test_the_four_register_and_compose_from_their_yaml(ext):
    mods, path = ext
    for name, reg in REGISTRIES.items():
        assert name in reg.names()
    cfg = load([*TOYS, "attack=ramp", path])
    assert type(cfg.plant) is mods["leak"].LeakConfig and cfg.plant.K == 1.2
    assert type(cfg.reward) is mods["huber"].HuberRewardConfig
    assert cfg.disturbance.kinds == ["step", "gust"] and cfg.disturbance.gust.period == 8.0
    # the copy of drift: its own node, drift's flat keys untouched
    assert cfg.attack.name == "ramp" and type(cfg.attack).nested == {"ramp"}
    assert isinstance(cfg.attack.ramp, mods["ramp"].RampParams)
    cfg = load([path, "attack.ramp.rate=0.3", "attack.rate=0.2"])
    assert cfg.attack.params("ramp").rate == 0.3 and cfg.attack.params("drift").rate == 0.2
    assert pickle.loads(pickle.dumps(cfg)) == cfg  # a sweep job's config goes to a worker
    # without the option files each still composes (the ConfigStore's option of its name);
    # the disturbance's file is what mixes in the step loads
    bare = load(["plant=leak", "reward=huber", "disturbance=gust", "attack=ramp"])
    assert bare.disturbance.kinds == ["gust"] and bare.attack.name == "ramp"
    # default training mix and evaluation suite read the registry
    assert "ramp" in cfg.train.attacks and "ramp" in cfg.eval.scenarios


@pytest.mark.parametrize(
    "override, key",
    [
        ("attack.ramp.rate_range=[0.3,0.1]", "attack.ramp.rate_range"),
        ("attack.ramp.rate=inf", "attack.ramp.rate"),
        ("disturbance.gust.period=0", "disturbance.gust.period"),
        ("reward.delta=-1", "reward.delta"),
        ("plant.leak_mean=1.5", "plant.leak_mean"),
    ],
)
def test_a_bad_value_is_a_one_line_error_naming_its_key(ext, override, key):
    _, path = ext
    with pytest.raises(ConfigError) as err:
        load([*TOYS, path, override])
    assert err.value.key == key and "\n" not in str(err.value)
    assert str(err.value).startswith(f"{key}=")


def test_the_env_runs_the_four(ext):
    _, path = ext
    over = [*TOYS, path, "attack=ramp", "attack.timing=fixed", "episode.steps=50"]
    env = make_env(load(over), 4, dtype=torch.float64)
    td = env.rollout(40, break_when_any_done=False)
    nxt = td["next"]
    assert torch.isfinite(nxt["reward"]).all()
    assert (nxt["plant", "d"] != 0).any()  # the load acts
    active = nxt["attack", "active"]
    assert active.any() and (nxt["attack", "id"][active] == ATTACKS.index("ramp")).all()
    assert (env.base_env.st.a != env.base_env.cfg.leak_mean).all()  # drawn per episode


def test_the_copy_of_drift_corrupts_as_drift_does(ext):
    """Same parameters, same draws: ``ramp`` gives ``drift``'s measurements bit for bit."""
    _, path = ext
    meas = {}
    for name in ("drift", "ramp"):
        over = [path, f"attack={name}", "attack.timing=fixed"]
        env = make_env(load([*over, "episode.steps=50"]), 4, controller=False, reward=False)
        torch.manual_seed(0)
        td = env.rollout(40, break_when_any_done=False)
        assert td["next", "attack", "active"].any()
        meas[name] = td["next", "y_meas"]
    assert torch.equal(meas["drift"], meas["ramp"])


def test_evaluation_runs_the_attack_as_a_scenario_with_the_disturbance(ext):
    _, path = ext
    over = [*TOYS, path, *CHEAP, "controller=pid", "algo=none", "eval.scenarios=[none,ramp]"]
    res = evaluate(load([*over, "eval.magnitudes=[3]"]))
    mse = {row["scenario"]: row["mse"] for row in res.rows}
    assert {"none", "ramp", "ramp@3x", "all"} <= set(mse)
    assert all(math.isfinite(v) for v in mse.values())
    assert mse["none"] < mse["ramp"] < mse["ramp@3x"]  # the fixed PID follows the bias


@pytest.mark.slow  # a smoke training run (a few seconds more)
def test_smoke_training_with_the_reward(ext, tmp_path):
    from cps_bench.agents.training import train
    from cps_bench.envs.draws import seed_everything

    _, path = ext
    over = [*TOYS, path, "controller=pid", "algo=ppo", "debug=smoke", "train.attacks=[none,ramp]"]
    cfg = load(over)
    seed_everything(cfg.seed)
    res = train(cfg, job_dir=tmp_path)
    assert res.frames == cfg.train.total_frames
    with torch.no_grad():
        ev = evaluate(cfg, policy=res.policy, norm_state=res.norm_state)
    assert math.isfinite(ev.all_row["mse"])


# --------------------------------------------------------------------------- report, claims


def _sweep_jobs(extra: str = "huber", keep=None) -> list[report.Job]:
    """tests/report/test_report_claims.py's synthetic sweep plus the reward ``extra``: it dominates
    every reward on ReI and reverses RL-MPC's advantage, so pooling it would change claims 1,
    2 and 4."""
    from tests.report.test_report_claims import _curve, _jobs

    jobs = [j for j in _jobs() if keep is None or j.algo == "none" or j.reward in keep]
    for j in [j for j in _jobs() if j.reward == "exp"]:
        kpis = {sc: dict(row) for sc, row in j.kpis.items()}
        for row in kpis.values():
            row["rei"] += 1.0 if j.controller == "pid" else 0.5
            row["mse"] -= 0.2
        new = report.Job(Path(f"{j.path}_{extra}"), j.controller, j.algo, extra, j.seed, kpis)
        new.curves = {report_claims.RETURN_CURVE: _curve(j.controller, "pro")}
        jobs.append(new)
    return jobs


def test_claims_leave_the_extra_reward_out_and_their_verdicts_unchanged(ext):
    from tests.report.test_report_claims import _jobs

    base = report_claims.evaluate_claims(report.group_jobs(_jobs()), n_boot=200)
    configs = report.group_jobs(_sweep_jobs())
    assert any(c.reward == "huber" for c in configs)
    got = report_claims.evaluate_claims(configs, n_boot=200)
    assert [c.verdict for c in got] == [c.verdict for c in base]
    assert [c.tests for c in got] == [c.tests for c in base]  # the same checks, same numbers
    assert report_claims.other_rewards(configs) == ["huber"]
    md = "\n".join(report_claims.claims_md(got, 200, report_claims.other_rewards(configs)))
    assert "are not part of these claims: `huber`" in md


def test_claims_that_name_missing_rewards_are_not_tested(ext, tmp_path):
    configs = report.group_jobs(_sweep_jobs(keep={"lya"}))  # lya and huber only
    claims = {c.number: c for c in report_claims.evaluate_claims(configs, n_boot=100)}
    for n in (1, 2, 3):
        assert claims[n].verdict == report_claims.NOT_TESTED, n
    assert claims[1].missing == ("exp", "pro", "lin") and claims[3].missing == ("pro", "lin", "exp")
    assert claims[4].verdict == "holds"  # pooled over lya alone: +0.2 on every seed
    assert [t.mean for t in claims[4].tests] == pytest.approx([0.2, 0.2])
    md = "\n".join(report_claims.claims_md(list(claims.values()), 100))
    assert "| 3 | `pro` and `lin` converge faster but are less robust | **not tested" in md
    path = report_claims.write_claims_md(tmp_path / "claims.md", list(claims.values()), 100)
    assert "3 not tested (rewards missing)." in path.read_text()


def test_the_report_lists_the_reward(ext, tmp_path):
    from tests.report.test_report_claims import _write

    for n, job in enumerate(_sweep_jobs()):
        _write(tmp_path / "sweep" / f"{n}_{job.path}", job)
    res = report.build_report(tmp_path / "sweep", n_boot=100)
    out = tmp_path / "sweep" / "report"
    assert {"pid/ppo/huber", "mpc/ddpg/huber"} <= set(res.configurations)
    labels = res.configurations
    assert labels.index("pid/ppo/lin") < labels.index("pid/ppo/huber")  # the registry's order
    kpis = (out / "kpis.csv").read_text()
    assert ",huber," in kpis
    assert "`pid/ppo/huber`" in (out / "kpis.md").read_text()
    claims = (out / "claims.md").read_text()
    assert "are not part of these claims: `huber`" in claims
    assert res.claims == {
        1: "undecided",
        2: "does not hold",
        3: "undecided",
        4: "holds",
        5: "holds",
        6: "holds",
    }
