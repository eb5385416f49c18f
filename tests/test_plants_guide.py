"""docs/plants.md's own plant, run from the page: its code blocks become a module and an
option file, the plant registers, and a baseline evaluation and a smoke training run go
through it end to end (so the guide cannot fall out of date)."""

from __future__ import annotations

import importlib.util
import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cps_bench.agents.training import train
from cps_bench.config.registry import PLANTS
from cps_bench.config.schema import ConfigError, load
from cps_bench.controllers.assembly import make_env
from cps_bench.controllers.base import controller_of
from cps_bench.envs.draws import seed_everything
from cps_bench.evaluation.evaluate import evaluate
from tests.registered import unregister

# the yaml sits outside conf/, so the option is in the ConfigStore too (Hydra's notice of it)
pytestmark = pytest.mark.filterwarnings("ignore:'plant/msd' is validated against ConfigStore")

GUIDE = Path(__file__).resolve().parents[1] / "docs" / "plants.md"


def blocks(lang: str) -> list[str]:
    return re.findall(rf"^```{lang}\n(.*?)^```", GUIDE.read_text(), flags=re.S | re.M)


@pytest.fixture(scope="module")
def guide(tmp_path_factory):
    """The guide's module imported from a file (it registers ``plant=msd``), its yaml on the
    search path; both removed afterwards."""
    tmp = tmp_path_factory.mktemp("guide")
    code = "\n\n".join(blocks("python"))
    (tmp / "msd.py").write_text(code)
    (yaml,) = blocks("yaml")
    (tmp / "conf" / "plant").mkdir(parents=True)
    (tmp / "conf" / "plant" / "msd.yaml").write_text(yaml)
    spec = importlib.util.spec_from_file_location("guide_msd", tmp / "msd.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["guide_msd"] = mod
    spec.loader.exec_module(mod)
    yield mod, f"hydra.searchpath=[file://{tmp / 'conf'}]"
    unregister(PLANTS, "msd")
    del sys.modules["guide_msd"]


def test_the_guide_has_its_blocks():
    assert len(blocks("python")) == 2 and len(blocks("yaml")) == 1
    assert 'PLANTS.register("msd"' in blocks("python")[-1]


def test_guide_plant_composes_from_its_yaml_and_checks_its_keys(guide):
    mod, path = guide
    cfg = load(["plant=msd", path])
    assert type(cfg.plant) is mod.MSDConfig and cfg.plant.mass_mean == 1.0
    assert PLANTS.names()[-1] == "msd"
    with pytest.raises(ConfigError, match=r"^plant\.mass_mean=0\.2 is not allowed"):
        load(["plant=msd", path, "plant.mass_mean=0.2"])
    with pytest.raises(ConfigError, match=r"^controller\.tuning='simc' is not allowed: plant=msd"):
        load(["plant=msd", path, "controller.tuning=simc"])


def test_guide_plant_dynamics_match_the_equation(guide):
    mod, path = guide
    cfg = load(["plant=msd", path, "channel=ideal"])
    env = make_env(cfg, 1, controller=False, reward=False, dtype=torch.float64)
    td = env.reset()
    m, c, k = float(env.base_env.st.mass[0]), cfg.plant.damping, cfg.plant.stiffness
    assert abs(m - 1.0) > 1e-3
    x, dt = np.zeros(2), cfg.plant.Ts / 400
    for u_cmd in np.linspace(0.0, 3.0, 40):
        td = env.step(td.set("action", torch.tensor([[u_cmd]], dtype=torch.float64)))["next"]
        u = u_cmd + float(td["plant", "d"][0])  # the load acts at the input (base class)
        for _ in range(400):  # explicit midpoint steps of m y'' + c y' + k y = u + d
            f = lambda s, u=u: np.array([s[1], (u - c * s[1] - k * s[0]) / m])  # noqa: E731
            x = x + dt * f(x + 0.5 * dt * f(x))
        assert float(td["plant", "y"][0]) == pytest.approx(x[0], abs=1e-6)
    # the nominal model: static gain 1/k, damping ratio c / (2 sqrt(k m)) = 0.4
    model = mod.MSDPlant.nominal_model(cfg.plant)
    assert model.dc_gain() == pytest.approx(1.0 / k, rel=1e-9)
    poles = np.log(np.linalg.eigvals(model.A).astype(complex)) / cfg.plant.Ts
    zeta = -poles[0].real / abs(poles[0])
    assert zeta == pytest.approx(0.8 / (2 * math.sqrt(1.0)), rel=1e-9)


@pytest.mark.slow
def test_guide_plant_baselines_evaluate_end_to_end(guide):
    _, path = guide
    over = ["plant=msd", path, "eval.episodes=2", "eval.heldout=[fdi_strong]"]
    mpc_cfg = load([*over, "controller=mpc"])
    assert controller_of(make_env(mpc_cfg, 1)).kf is not None  # 2 states: the Kalman filter
    for controller in ("mpc", "pid"):
        ev = evaluate(load([*over, f"controller={controller}"]))
        scenarios = [r["scenario"] for r in ev.rows]
        assert scenarios == ["none", "drift", "noise", "dos", "fdi", "fdi_strong", "all",
                             "all_heldout"]  # fmt: skip
        assert 0.0 < ev.all_row["mse"] < 0.5, controller  # tracks the references


@pytest.mark.slow  # a training run (~5 s); the guide's baselines run in the fast suite
def test_guide_plant_smoke_training(guide, tmp_path):
    _, path = guide
    cfg = load(["plant=msd", path, "controller=pid", "algo=ppo", "debug=smoke"])
    seed_everything(cfg.seed)
    res = train(cfg, job_dir=tmp_path)
    assert res.frames == cfg.train.total_frames
    with torch.no_grad():
        ev = evaluate(cfg, policy=res.policy, norm_state=res.norm_state)
    assert math.isfinite(ev.all_row["mse"]) and ev.all_row["mse"] < 0.5
