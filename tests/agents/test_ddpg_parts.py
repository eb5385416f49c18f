"""DDPG's learner does bit for bit what TorchRL's parts do: ``DDPGLoss`` with its TD(0)
targets and ``SoftUpdate``, the noise modules' annealing."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from cps_bench.agents import ddpg as D
from cps_bench.agents.privileged import N_PRIVILEGED
from cps_bench.agents.training import make_train_env
from cps_bench.config.schema import load
from cps_bench.envs.draws import seed_everything

UNIT = D.UNIT_KEY


@pytest.mark.parametrize("kind", [pytest.param("ou", marks=pytest.mark.slow), "gaussian"])
def test_anneal_noise_is_step(kind):
    cfg = load(["controller=pid", "algo=ddpg", f"algo.noise={kind}", "train.num_envs=2"])
    env = make_train_env(cfg)
    ours, ref = (D.make_noise(env, cfg.algo, 96_000) for _ in range(2))
    name = "eps" if kind == "ou" else "sigma"
    levels = []
    for frames in [320] * 250 + [7, 1, 0]:
        D.anneal_noise(ours, frames)
        ref.step(frames)
        assert torch.equal(getattr(ours, name), getattr(ref, name))
        levels.append(float(getattr(ours, name)))
    assert levels[0] < 1.0 and levels[-1] == pytest.approx(cfg.algo.noise_end)


def ddpg_update(loss_module, optim_actor, optim_critic, target_updater, batch, max_grad_norm, *,
                update_actor: bool, action_l2: float) -> torch.Tensor:  # fmt: skip
    """The reference: a critic step, then (if ``update_actor``) an actor step and a soft target
    update, all TorchRL's; ``[loss_value, loss_actor]`` (NaN: the actor not updated)."""
    loss_value, _ = loss_module.loss_value(batch)
    loss_value.backward()
    nn.utils.clip_grad_norm_(optim_critic.param_groups[0]["params"], max_grad_norm)
    optim_critic.step()
    optim_critic.zero_grad(set_to_none=True)
    if not update_actor:
        return torch.stack((loss_value.detach(), torch.full_like(loss_value, float("nan"))))
    loss_actor, _ = loss_module.loss_actor(batch)
    if action_l2 > 0:  # the actor shares its parameters with loss_module.actor_network_params
        a = loss_module.actor_network(batch.select("observation"))[UNIT]
        loss_actor = loss_actor + action_l2 * a.square().mean()
    loss_actor.backward()
    nn.utils.clip_grad_norm_(optim_actor.param_groups[0]["params"], max_grad_norm)
    optim_actor.step()
    optim_actor.zero_grad(set_to_none=True)
    target_updater.step()
    return torch.stack((loss_value, loss_actor)).detach()


def _random_batch(n: int, g: torch.Generator, obs_dim: int, act_dim: int) -> TensorDict:
    def nxt():
        return {
            "observation": torch.randn(n, obs_dim, generator=g),
            "privileged": torch.randn(n, N_PRIVILEGED, generator=g),
            "reward": torch.randn(n, 1, generator=g),
            "terminated": torch.rand(n, 1, generator=g) < 0.2,
            "done": torch.zeros(n, 1, dtype=torch.bool),
        }

    td = {
        "observation": torch.randn(n, obs_dim, generator=g),
        "privileged": torch.randn(n, N_PRIVILEGED, generator=g),
        UNIT: torch.rand(n, act_dim, generator=g) * 2 - 1,
        "next": nxt(),
    }
    return TensorDict(td, [n])


def _params(td) -> list[torch.Tensor]:
    return list(td.values(True, True))


@pytest.mark.parametrize(
    "over", [[], ["algo.loss_function=smooth_l1", "algo.action_l2=0", "algo.critic=actor_obs"]]
)
def test_learner_step_is_ddpg_update(over):
    """The learner's step of one seed gives TorchRL's update's losses, parameters, target
    parameters and optimiser states bit for bit over a run of updates, actor every other one."""
    cfg = load(["controller=pid", "algo=ddpg", "train.num_envs=2", *over])
    env = make_train_env(cfg)
    ours = D.DDPG(cfg, env, [0])
    seed_everything(0)  # TorchRL's modules on the same networks
    actor, critic, _ = D.make_ddpg_models(env, cfg.algo)
    lm, target_updater = D.make_loss(actor, critic, cfg.algo)
    optim_actor = torch.optim.Adam(_params(lm.actor_network_params), lr=cfg.algo.lr_actor, foreach=True)  # fmt: skip
    optim_critic = torch.optim.Adam(_params(lm.value_network_params), lr=cfg.algo.lr_critic, foreach=True)  # fmt: skip
    obs_dim = env.observation_spec["observation"].shape[-1]
    gens = [torch.Generator().manual_seed(1), torch.Generator().manual_seed(1)]
    keys = ["observation", UNIT, "privileged", *(("next", k) for k in ("observation",
            "reward", "terminated", "privileged"))]  # fmt: skip
    for i in range(12):
        b_ref, b_ours = (_random_batch(64, g, obs_dim, 3) for g in gens)
        lr = ddpg_update(lm, optim_actor, optim_critic, target_updater, b_ref,
                         cfg.algo.max_grad_norm, update_actor=i % 2 == 0,
                         action_l2=cfg.algo.action_l2)  # fmt: skip
        mb = {k: b_ours.get(k).unsqueeze(0) for k in keys}
        lo = ours.step(mb, update_actor=i % 2 == 0)[0]
        assert torch.equal(lr.nan_to_num(7.0), lo.nan_to_num(7.0)), i
    pairs = [
        (ours.actor, lm.actor_network_params),
        (ours.critic, lm.value_network_params),
        (ours.target_actor, lm.target_actor_network_params),
        (ours.target_critic, lm.target_value_network_params),
    ]
    for mine, theirs in pairs:
        assert all(torch.equal(p[0], q) for p, q in zip(mine, _params(theirs), strict=True))
    moved = sum(float((p - q).detach().abs().sum()) for p, q in zip(ours.actor, ours.target_actor))
    assert moved > 1e-3  # the updates changed the actor (its target lags)
    for mine, theirs in ((ours.optim_actor, optim_actor), (ours.optim_critic, optim_critic)):
        sa, sb = mine.state_dict()["state"], theirs.state_dict()["state"]
        assert len(sa) == len(sb) == 6
        for i in sa:
            assert torch.equal(sa[i]["exp_avg_sq"][0], sb[i]["exp_avg_sq"])
