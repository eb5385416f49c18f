"""Seeds as a batch dimension: the parts the learners share (:mod:`cps_bench.agents.loop`).

A training run trains the S seeds of one configuration in one process (a single seed: S =
1), on one env of ``S * train.num_envs`` episodes laid out group-major (group ``k`` = rows
``k*N .. k*N+N-1`` draws what the training env of ``seeds[k]`` alone draws). Every network
parameter is stacked ``[S, ...]`` and the MLPs run as batched matmuls (``torch.baddbmm``)
on ``[S, N, d]``; each seed's loss is its own batch mean and the seeds' losses are summed,
so each seed's gradient is its own; gradient-norm clipping is computed per seed, and one
Adam over the stacked parameters is per seed exact (Adam is elementwise). One seed runs
``nn.Linear``'s kernels (:func:`stacked_mlp`): its run is bit for bit the run of TorchRL's
modules on that seed alone.

Randomness: each seed keeps its own ``torch.Generator``, started from the global torch RNG
state its networks leave after ``seed_everything(seed)`` (:func:`build_seeds`). Every
random number the seed's training draws after that point (exploration noise, minibatch
permutations, replay indices) comes from its own generator, with the same calls on the
same shapes in the same order whatever the other seeds of the run, so a seed's draws do
not depend on the set it is trained in.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from tensordict.nn import TensorDictModule
from torch import nn

from cps_bench.agents.common import BoxMap
from cps_bench.envs.draws import seed_everything

if TYPE_CHECKING:
    pass

# --------------------------------------------------------------------------- layout, MLPs


def groups(x: torch.Tensor, S: int) -> torch.Tensor:
    """``[S*N, ...]`` (group-major rows) as ``[S, N, ...]`` (a view)."""
    return x.reshape(S, x.shape[0] // S, *x.shape[1:])


def linear_layers(mlp: nn.Module) -> list[nn.Linear]:
    """The ``nn.Linear`` layers of ``mlp`` in forward order."""
    return [m for m in mlp.modules() if isinstance(m, nn.Linear)]


def stack_mlps(mlps: list[nn.Module], *, grad: bool = True) -> list[torch.Tensor]:
    """The parameters of S equal-shaped MLPs stacked: ``[W_1 [S,o,i], b_1 [S,o], W_2, ...]``."""
    out = []
    for layers in zip(*(linear_layers(m) for m in mlps)):
        for name in ("weight", "bias"):
            t = torch.stack([getattr(layer, name).detach() for layer in layers]).clone()
            out.append(t.requires_grad_(grad))
    return out


def stacked_mlp(x: torch.Tensor, params: list[torch.Tensor], activation) -> torch.Tensor:
    """``x`` ``[S, B, in]`` through S MLPs (Linear, act, ..., Linear) with stacked parameters."""
    n = len(params) // 2
    # One seed: nn.Linear's kernels. A batched matmul of one seed gives the same forward,
    # but its weight gradient sums in another order for inputs of 4 to 11 features, and a
    # single seed's run is then not TorchRL's MLP's run bit for bit.
    if x.shape[0] == 1:  # (squeeze: a view whose backward is a view, unlike [0]'s)
        y = x.squeeze(0)
        for i in range(n):
            y = F.linear(y, params[2 * i].squeeze(0), params[2 * i + 1].squeeze(0))
            if i < n - 1:
                y = activation(y)
        return y.unsqueeze(0)
    for i in range(n):
        w, b = params[2 * i], params[2 * i + 1]
        x = torch.baddbmm(b.unsqueeze(1), x, w.transpose(1, 2))
        if i < n - 1:
            x = activation(x)
    return x


def unstack_mlp(params: list[torch.Tensor], k: int, mlp: nn.Module) -> nn.Module:
    """Copy seed ``k``'s slice of ``params`` into ``mlp``'s linear layers; returns ``mlp``."""
    with torch.no_grad():
        for i, layer in enumerate(linear_layers(mlp)):
            layer.weight.copy_(params[2 * i][k])
            layer.bias.copy_(params[2 * i + 1][k])
    return mlp


def clip_grad_norm_per_seed(params: list[torch.Tensor], max_norm: float) -> torch.Tensor:
    """``nn.utils.clip_grad_norm_`` of each seed's own slice (dim 0); returns the norms ``[S]``."""
    if params[0].shape[0] == 1:  # one seed: the whole tensors, torch's own (its foreach kernels)
        return nn.utils.clip_grad_norm_(params, max_norm).reshape(1)
    norms = torch.stack([p.grad.flatten(1).norm(dim=1) for p in params])  # [n_params, S]
    total = norms.norm(dim=0)
    coef = (max_norm / (total + 1e-6)).clamp(max=1.0)
    for p in params:
        p.grad.mul_(coef.view(-1, *([1] * (p.dim() - 1))))
    return total


class StackedBoundedMLP(BoxMap):
    """``center + half_range * tanh(mlp_k(obs))`` for S seeds on a group-major batch.

    The deterministic policy of a training run: reads ``[S*E, d]`` (group ``k`` = rows
    ``k*E .. k*E+E-1``) and returns each group's action under its own seed's actor, what
    :class:`~cps_bench.agents.common.BoundedMLP` of that seed returns (to float32 rounding;
    exactly for one seed).

    Args:
        params: the stacked actor MLP parameters (copied, no gradient).
        activation: the MLP's hidden activation (``torch.tanh`` | ``torch.relu``).
        low, high: action bounds ([act_dim]).
    """

    def __init__(self, params: list[torch.Tensor], activation, low, high):
        super().__init__(low, high)
        self.params = nn.ParameterList([nn.Parameter(p.detach().clone(), False) for p in params])
        self.activation = activation
        self.seeds = int(params[0].shape[0])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = stacked_mlp(groups(obs, self.seeds), list(self.params), self.activation)
        return super().forward(torch.tanh(x)).reshape(obs.shape[0], -1)


def stacked_policy(params, activation, low, high) -> TensorDictModule:
    """:class:`StackedBoundedMLP` as a module reading ``"observation"``, writing ``"action"``."""
    net = StackedBoundedMLP(params, activation, low, high)
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action"]).eval()


# --------------------------------------------------------------------------- randomness


class SeedGenerators:
    """One ``torch.Generator`` per seed, each started from a saved global RNG state.

    Args:
        states: ``torch.get_rng_state()`` of each seed's single-seed run at the point where
            its learner starts drawing (after its models are built).
    """

    def __init__(self, states: list[torch.Tensor]):
        self.gens = []
        for st in states:
            g = torch.Generator()
            g.set_state(st.clone())
            self.gens.append(g)

    def __len__(self) -> int:
        return len(self.gens)

    def randn(self, *shape: int) -> torch.Tensor:
        """``[S, *shape]``: seed ``k``'s ``torch.randn(shape)``."""
        return torch.stack([torch.randn(shape, generator=g) for g in self.gens])

    def normal(self, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
        """``[S, *mean.shape]``: seed ``k``'s ``torch.normal(mean, std)``."""
        return torch.stack([torch.normal(mean, std, generator=g) for g in self.gens])

    def randperm(self, n: int) -> torch.Tensor:
        """``[S, n]``: seed ``k``'s ``torch.randperm(n)``."""
        return torch.stack([torch.randperm(n, generator=g) for g in self.gens])

    def randint(self, high: int, n: int) -> torch.Tensor:
        """``[S, n]``: seed ``k``'s ``torch.randint(0, high, (n,))``."""
        return torch.stack([torch.randint(0, high, (n,), generator=g) for g in self.gens])

    def state_dict(self) -> list[torch.Tensor]:
        return [g.get_state() for g in self.gens]

    def load_state_dict(self, states: list[torch.Tensor]) -> None:
        for g, st in zip(self.gens, states):
            g.set_state(st.clone())


def take(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``x`` ``[S, M, ...]`` indexed per seed by ``idx`` ``[S, n]``: ``[S, n, ...]``."""
    rows = torch.arange(x.shape[0]).unsqueeze(1)
    return x[rows, idx]


# --------------------------------------------------------------------------- building


def build_seeds(seeds: list[int], build: Callable[[], Any]) -> tuple[list[Any], SeedGenerators]:
    """``build()`` once per seed, after ``seed_everything(seed)``: each seed's networks as
    that seed's run builds them (a single seed's run too).

    Returns:
        The S results and the seeds' :class:`SeedGenerators`, seed ``k``'s started from the
        global torch RNG state right after its build.
    """
    out, states = [], []
    for seed in seeds:
        seed_everything(int(seed))
        out.append(build())
        states.append(torch.get_rng_state())
    return out, SeedGenerators(states)


def linear_params(mlp: nn.Module) -> list[torch.Tensor]:
    """``[W_1, b_1, W_2, b_2, ...]`` of ``mlp``'s linear layers (what :func:`stack_mlps` stacks)."""
    return [t for layer in linear_layers(mlp) for t in (layer.weight, layer.bias)]


def action_bounds(env) -> tuple[torch.Tensor, torch.Tensor]:
    spec = env.action_spec_unbatched
    return spec.space.low.clone(), spec.space.high.clone()


# --------------------------------------------------------------------------- group norms


def group_norm_states(wrapper, S: int) -> list[dict]:
    """Each group's observation-norm state in the single-seed ``RunningNorm`` form.

    ``count`` ``[]``, ``sum`` and ``sum_sq`` ``[dim]``: what ``policy.pt`` stores and the
    evaluation env loads. A grouped norm keeps them stacked (``count`` ``[S]``, sums
    ``[S, dim]``); a plain one (an env of one group of statistics) is every seed's.
    """
    norm = wrapper.norm
    if hasattr(norm, "group_state"):  # a grouped norm (GroupedRunningNorm)
        return [{k: v.detach().clone() for k, v in norm.group_state(i).items()} for i in range(S)]
    state = norm.state_dict()
    if state["sum"].dim() == 1:
        return [{k: v.detach().clone() for k, v in state.items()} for _ in range(S)]
    return [{k: v[i].detach().clone() for k, v in state.items()} for i in range(S)]


def normalise_state(x: torch.Tensor, state: dict, eps: float, clip: float) -> torch.Tensor:
    """``RunningNorm.normalise`` of rows ``x`` ``[..., dim]`` with the statistics ``state``."""
    n = float(state["count"])
    if n == 0:
        return x
    n = max(n, 1.0)
    mean = state["sum"] / n
    var = (state["sum_sq"] / n - mean.square()).clamp(min=0.0)
    loc = mean.to(x.dtype)
    scale = (var + eps).sqrt().reciprocal().to(x.dtype)
    return ((x - loc) * scale).clamp(-clip, clip)


def normalise_groups(wrapper, raw: torch.Tensor) -> torch.Tensor:
    """``ControllerWrapper.normalise_raw`` per seed: ``raw`` ``[S, n, obs_dim]`` rows of
    ``"observation_raw"``, seed ``k``'s normalised with group ``k``'s statistics now."""
    S, norm = raw.shape[0], wrapper.norm
    d = int(norm.sum.shape[-1])
    out = [
        normalise_state(raw[k, :, :d], st, norm.eps, norm.clip)
        for k, st in enumerate(group_norm_states(wrapper, S))
    ]
    return torch.cat((torch.stack(out), raw[:, :, d:]), -1)
