from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.controllers.pid import pid_law, simc_gains

KW = dict(Ts=0.1, alpha_d=0.2, i_max=10.0, u_min=0.0, u_max=10.0)


def t(*v):
    return torch.tensor(v, dtype=torch.float64)


def test_pid_law_hand_computed():
    # e=0.5, e_prev=0.3, I_prev=1.0, D_prev=0.4, gains (2, 0.5, 0.1)
    u, i, d = pid_law(t(0.5), t(0.3), t(1.0), t(0.4), t([2.0, 0.5, 0.1]), **KW)
    # I = 1.0 + 0.05 = 1.05 ; D = 0.8*0.4 + 0.2*(0.2/0.1) = 0.32 + 0.4 = 0.72
    # u = 2*0.5 + 0.5*1.05 + 0.1*0.72 = 1.0 + 0.525 + 0.072 = 1.597
    torch.testing.assert_close(i, t(1.05))
    torch.testing.assert_close(d, t(0.72))
    torch.testing.assert_close(u, t(1.597))


def test_anti_windup_clamps_integral():
    u, i, _ = pid_law(t(5.0), t(5.0), t(9.8), t(0.0), t([0.0, 1.0, 0.0]), **KW)
    assert float(i) == 10.0  # 9.8 + 0.5 clipped at I_max
    u, i, _ = pid_law(t(-5.0), t(-5.0), t(-9.9), t(0.0), t([0.0, 1.0, 0.0]), **KW)
    assert float(i) == -10.0 and float(u) == 0.0  # output saturated at u_min


def test_output_saturation():
    u, _, _ = pid_law(t(100.0), t(100.0), t(0.0), t(0.0), t([1.0, 0.0, 0.0]), **KW)
    assert float(u) == 10.0


def test_derivative_filter_is_first_order_lowpass():
    # a unit error step: D_k = alpha/Ts at k=0 then decays by (1 - alpha) each step
    d = t(0.0)
    e_prev = t(0.0)
    seq = []
    for _ in range(4):
        e = t(1.0)
        _, _, d = pid_law(e, e_prev, t(0.0), d, t([0.0, 0.0, 1.0]), **KW)
        e_prev = e
        seq.append(float(d))
    assert seq == pytest.approx([2.0, 1.6, 1.28, 1.024])


def test_simc_gains():
    kp, ki, kd = simc_gains(1.5, 2.0, theta=0.1, tau_c=1.0)
    assert kp == pytest.approx(2.0 / (1.5 * 1.1))
    assert ki == pytest.approx(kp / 2.0) and kd == 0.0


PAPER = ["controller.action_mode=increment", "controller.obs=paper"]  # the paper's RL-PID


def test_wrapper_gain_projection_at_bounds():
    cfg = load(["controller=pid", "channel=ideal", *PAPER])
    env = make_env(cfg, 2)
    td = env.reset()
    ctrl = env.transform[2]
    for _ in range(200):  # push Kp up and Kd down every step
        td.set("action", torch.tensor([[0.1, 0.0, -0.02], [-0.1, 0.1, 0.02]]))
        td = env.step(td)["next"]
    gains = td["controller", "params"]
    torch.testing.assert_close(gains[0], torch.tensor([10.0, 0.5, 0.0]))
    torch.testing.assert_close(gains[1], torch.tensor([0.0, 10.0, 2.0]))
    obs = td["observation"]
    torch.testing.assert_close(obs[:, 4:7], torch.tensor([[1.0, 0.05, 0.0], [0.0, 1.0, 1.0]]))
    # gains reset per episode
    out = env.reset()
    torch.testing.assert_close(out["controller", "params"], torch.tensor([[1.0, 0.5, 0.05]] * 2))
    assert torch.all(ctrl.integ.abs() <= 0.1 * 2.0 + 1e-6)


def test_wrapper_applies_pid_law_on_measurement():
    cfg = load(
        ["controller=pid", "channel=lossy", "attack=fdi", "attack.start=0.0", "attack.end=0.5"]
        + PAPER
    )
    env = make_env(cfg, 3)
    td = env.reset()
    ctrl = env.transform[2]
    integ = torch.zeros(3)
    deriv = torch.zeros(3)
    e_prev = td["ref", "r"] - td["y_meas"]
    gains = torch.tensor([1.0, 0.5, 0.05]).expand(3, 3)
    for _ in range(30):
        a = torch.rand(3, 3) * 0.02 - 0.01
        td.set("action", a)
        gains = (gains + a).clamp(torch.tensor([0.0, 0.0, 0.0]), torch.tensor([10.0, 10.0, 2.0]))
        e = td["ref", "r"] - td["y_meas"]  # the measured (attacked) error
        u_ref, integ, deriv = pid_law(e, e_prev, integ, deriv, gains, **KW)
        e_prev = e
        nxt = env.step(td)["next"]
        torch.testing.assert_close(nxt["controller", "u"], u_ref)
        torch.testing.assert_close(nxt["plant", "u"], u_ref)  # sensor attack: u reaches the plant
        td = nxt
    assert ctrl.compute_ns_max > 0


def test_pid_simc_option_changes_start_gains():
    env = make_env(load(["controller=pid", "controller.tuning=simc"]), 1)
    gains = env.reset()["controller", "params"][0]
    assert gains[0] == pytest.approx(2.0 / (1.5 * 1.1), rel=1e-5) and gains[2] == 0.0


def test_wrapper_specs_batched():
    check_env_specs(make_env(load(["controller=pid"]), 4, attacks=["none", "dos"]))
