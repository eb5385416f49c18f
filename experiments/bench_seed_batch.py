"""DDPG's gradient step for several seeds at once: stacked parameters against one seed at a time.

The seeds of one configuration as a batch dimension (the direction of batching seeds in one
process): every parameter of the S actors, critics and target networks stacked into one
tensor ``[S, ...]``, the MLPs as batched matmuls (``baddbmm``), one Adam over the stacked
parameters (Adam is elementwise: per seed exact), the gradient-norm clip computed per seed,
the soft target update one ``_foreach_lerp_``. Against the trainer's own step
(:class:`cps_bench.agents.ddpg.TensorUpdate`, one seed after the other) on the same batches.
The S learners are built as the trainer builds them (``seed_everything(seed)``, the training
env, ``DDPG``), so they start from each seed's own initial networks.

It checks that both give the same parameters after ``--updates`` steps (to float32
rounding: a batched matmul sums in another order) and reports the CPU time per step of all
seeds, one torch thread, medians over ``--repeats``.

    python experiments/bench_seed_batch.py --seeds 5 --out experiments/results/bench_seed_batch.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
import torch.nn.functional as F

from cps_bench.agents import ddpg as D
from cps_bench.config import load
from cps_bench.envs.draws import seed_everything
from cps_bench.training import make_train_env


def stacked_mlp(x: torch.Tensor, params: list[torch.Tensor]) -> torch.Tensor:
    """``x`` [S, B, in] through S MLPs (Linear, ReLU, ..., Linear) with stacked parameters."""
    n = len(params) // 2
    for i in range(n):
        w, b = params[2 * i], params[2 * i + 1]
        x = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
        if i < n - 1:
            x = torch.relu(x)
    return x


def clip_per_seed(params: list[torch.Tensor], max_norm: float) -> None:
    """``clip_grad_norm_`` of each seed's own parameters (the stacked dim 0)."""
    norms = torch.stack([p.grad.flatten(1).norm(dim=1) for p in params])  # [n_params, S]
    coef = (max_norm / (norms.norm(dim=0) + 1e-6)).clamp(max=1.0)
    for p in params:
        p.grad.mul_(coef.view(-1, *([1] * (p.dim() - 1))))


class StackedUpdate:
    """:class:`~cps_bench.agents.ddpg.TensorUpdate` for S seeds at once (stacked parameters)."""

    def __init__(self, algos: list[D.DDPG]):
        def stack(name: str, grad: bool) -> list[torch.Tensor]:
            lists = [getattr(a.step, name) for a in algos]
            out = [torch.stack([p.detach() for p in ps]).clone() for ps in zip(*lists)]
            return [p.requires_grad_(grad) for p in out]

        self.actor, self.critic = stack("actor", True), stack("critic", True)
        self.target_actor, self.target_critic = stack("target_actor", False), stack("target_critic", False)  # fmt: skip
        algo = algos[0].algo
        self.algo, self.gamma, self.keys = algo, algos[0].step.gamma, algos[0].step.keys
        self.opt_actor = torch.optim.Adam(self.actor, lr=algo.lr_actor, foreach=True)
        self.opt_critic = torch.optim.Adam(self.critic, lr=algo.lr_critic, foreach=True)

    def _q(self, batch: dict, a, params, nxt: bool = False):
        state = [batch[("next", k) if nxt else k] for k in self.keys]
        return stacked_mlp(torch.cat([*state, a], -1), params)

    def __call__(self, batch: dict) -> None:
        algo = self.algo
        with torch.no_grad():
            a2 = torch.tanh(stacked_mlp(batch[("next", "observation")], self.target_actor))
            q2 = self._q(batch, a2, self.target_critic, nxt=True)
            not_term = (~batch[("next", "terminated")]).int()
            target = batch[("next", "reward")] + self.gamma * not_term * q2
        pred = self._q(batch, batch[D.UNIT_KEY], self.critic)
        # the mean over each seed's batch, summed over seeds: each seed's gradient is its own
        F.mse_loss(pred, target, reduction="none").mean(dim=(1, 2)).sum().backward()
        clip_per_seed(self.critic, algo.max_grad_norm)
        self.opt_critic.step()
        self.opt_critic.zero_grad(set_to_none=True)
        obs = batch["observation"]
        a = torch.tanh(stacked_mlp(obs, self.actor))
        q = self._q(batch, a, [p.detach() for p in self.critic])
        loss = (-q).mean(dim=(1, 2))
        if algo.action_l2 > 0:
            a_again = torch.tanh(stacked_mlp(obs, self.actor))
            loss = loss + algo.action_l2 * a_again.square().mean(dim=(1, 2))
        loss.sum().backward()
        clip_per_seed(self.actor, algo.max_grad_norm)
        self.opt_actor.step()
        self.opt_actor.zero_grad(set_to_none=True)
        tgt, src = self.target_actor + self.target_critic, self.actor + self.critic
        torch._foreach_lerp_(tgt, [p.detach() for p in src], algo.tau)


def random_batch(S: int, B: int, obs_dim: int, act_dim: int, g: torch.Generator) -> dict:
    def r(*shape):
        return torch.randn(*shape, generator=g)

    return {
        "observation": r(S, B, obs_dim),
        "privileged": r(S, B, 2),
        D.UNIT_KEY: torch.rand(S, B, act_dim, generator=g) * 2 - 1,
        ("next", "observation"): r(S, B, obs_dim),
        ("next", "privileged"): r(S, B, 2),
        ("next", "reward"): r(S, B, 1),
        ("next", "terminated"): torch.rand(S, B, 1, generator=g) < 0.05,
        ("next", "done"): torch.zeros(S, B, 1, dtype=torch.bool),
    }


def per_seed(batch: dict, s: int):
    from tensordict import TensorDict

    td = TensorDict({}, [batch["observation"].shape[1]])
    for k, v in batch.items():
        td.set(k, v[s])
    return td


def build(S: int) -> list[D.DDPG]:
    cfg = load(["controller=pid", "algo=ddpg"])
    algos = []
    for s in range(S):
        seed_everything(s)
        algos.append(D.DDPG(cfg, make_train_env(cfg)))
    return algos


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--updates", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    S, B = args.seeds, 256
    algos = build(S)
    stacked = StackedUpdate(algos)
    obs_dim = algos[0].env.observation_spec["observation"].shape[-1]
    g = torch.Generator().manual_seed(0)
    batches = [random_batch(S, B, obs_dim, 3, g) for _ in range(args.updates)]
    singles = [[per_seed(b, s) for s in range(S)] for b in batches]
    times = {"one_seed_at_a_time": [], "stacked": []}
    for rep in range(args.repeats):
        t0 = time.process_time()
        for per in singles:
            for a, td in zip(algos, per):
                a.step(a.optim_actor, a.optim_critic, a.target_updater, td)
        times["one_seed_at_a_time"].append((time.process_time() - t0) / args.updates)
        t0 = time.process_time()
        for b in batches:
            stacked(b)
        times["stacked"].append((time.process_time() - t0) / args.updates)
        if rep == 0:  # after the same updates on the same batches: the same networks
            diff = max(
                float((p[s] - q).detach().abs().max())
                for s, a in enumerate(algos)
                for p, q in zip(stacked.actor + stacked.critic, a.step.actor + a.step.critic)
            )
    med = {k: statistics.median(v) * 1e3 for k, v in times.items()}
    out = {
        "seeds": S,
        "batch_size": B,
        "updates": args.updates,
        "cpu_ms_per_step_all_seeds": med,
        "speedup": med["one_seed_at_a_time"] / med["stacked"],
        "max_abs_param_diff_after_first_repeat": diff,
    }
    print(json.dumps(out, indent=2))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
