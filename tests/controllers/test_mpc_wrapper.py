from __future__ import annotations

import torch
from torchrl.envs.utils import check_env_specs

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.controllers.mpc import solve_mpc
from tests.controllers.qp_faults import corrupt_all
from tests.tasks import PAPER_TASK

# the paper's RL-MPC on the paper's task
PAPER = ["controller.action_mode=increment", "controller.obs=paper", *PAPER_TASK]


def test_specs_batched_and_single():
    check_env_specs(make_env(load(["controller=mpc"]), 4, attacks=["none", "fdi"]))
    check_env_specs(make_env(load(["controller=mpc"]), 1))


def test_weights_projected_and_observed():
    env = make_env(load(["controller=mpc", "channel=ideal", *PAPER]), 2)
    td = env.reset()
    for _ in range(150):
        td.set("action", torch.tensor([[1.0, -0.1], [-1.0, 0.1]]))
        td = env.step(td)["next"]
    torch.testing.assert_close(
        td["controller", "params"], torch.tensor([[100.0, 0.01], [0.1, 10.0]])
    )
    torch.testing.assert_close(td["observation"][:, 4:6], torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
    assert td["observation"].shape == (2, 6)


def test_batched_and_reference_solvers_agree_in_closed_loop():
    env = make_env(load(["controller=mpc", *PAPER]), 6, attacks=["noise"])
    ctrl = env.transform[2]
    td = env.reset()
    for _ in range(40):
        td.set("action", torch.rand(6, 2) * torch.tensor([2.0, 0.2]) - torch.tensor([1.0, 0.1]))
        y, r = td["y_meas"].double(), td["ref", "r"].double()
        w = (ctrl.params + td["action"]).clamp(ctrl.param_low, ctrl.param_high).double()
        ref, ok = solve_mpc(ctrl.qp, "cvxpy", y, r, ctrl.u.double(), w[:, 0], w[:, 1])
        td = env.step(td)["next"]
        assert ok.all()
        torch.testing.assert_close(td["controller", "u"].double(), ref, atol=1e-5, rtol=0)


def test_failed_solve_holds_previous_input_and_counts(monkeypatch):
    env = make_env(load(["controller=mpc", "channel=ideal", *PAPER]), 3)
    ctrl = env.transform[2]
    td = env.reset()
    for _ in range(10):
        td.set("action", torch.zeros(3, 2))
        td = env.step(td)["next"]
    u_before = td["controller", "u"].clone()

    with monkeypatch.context() as mp:
        # every solver path returns garbage: the KKT check must refuse it
        corrupt_all(mp, ctrl.qp, lambda u: u + 3.0)
        td.set("action", torch.zeros(3, 2))
        nxt = env.step(td)["next"]
    torch.testing.assert_close(nxt["controller", "u"], u_before)
    assert ctrl.fallbacks == 3
    nxt.set("action", torch.zeros(3, 2))
    env.step(nxt)
    assert ctrl.fallbacks == 3
