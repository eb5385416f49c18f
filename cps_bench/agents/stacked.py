"""Several seeds of one configuration as a batch dimension: the parts the stacked learners share.

A seed set trains the S seeds of one configuration in one process, on one env of
``S * train.num_envs`` episodes laid out group-major (group ``k`` = rows ``k*N .. k*N+N-1``
draws what the single-seed env of ``seeds[k]`` draws). Every network parameter is stacked
``[S, ...]`` and the MLPs run as batched matmuls (``torch.baddbmm``) on ``[S, N, d]``; each
seed's loss is its own batch mean and the seeds' losses are summed, so each seed's gradient
is its single-seed gradient; gradient-norm clipping is computed per seed, and one Adam over
the stacked parameters is per seed exact (Adam is elementwise).

Randomness: each seed keeps its own ``torch.Generator``, started from the global torch RNG
state its single-seed run has after building its models (:func:`build_single`). Every
random number the single-seed run draws from the global generator after that point
(exploration noise, minibatch permutations, replay indices) seed ``k`` draws from its own
generator, with the same calls on the same shapes in the same order, so the set draws
exactly what the S single-seed runs draw.

:data:`STACKED` maps an algorithm's name to its stacked learner
(:mod:`cps_bench.agents.ppo_stacked`, :mod:`cps_bench.agents.ddpg_stacked`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn

from cps_bench.agents.common import BoxMap, deterministic_policy, make_mlp
from cps_bench.controllers.base import controller_of
from cps_bench.envs.draws import seed_everything

if TYPE_CHECKING:
    from cps_bench.agents.loop import Algorithm
    from cps_bench.config.schema import Config

STACKED: dict[str, type[StackedAlgorithm]] = {}


def register_stacked(name: str):
    """Class decorator: the stacked learner of the registered algorithm ``name``."""

    def deco(cls):
        STACKED[name] = cls
        return cls

    return deco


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
    norms = torch.stack([p.grad.flatten(1).norm(dim=1) for p in params])  # [n_params, S]
    total = norms.norm(dim=0)
    coef = (max_norm / (total + 1e-6)).clamp(max=1.0)
    for p in params:
        p.grad.mul_(coef.view(-1, *([1] * (p.dim() - 1))))
    return total


class StackedBoundedMLP(BoxMap):
    """``center + half_range * tanh(mlp_k(obs))`` for S seeds on a group-major batch.

    The deterministic policy of a seed set: reads ``[S*E, d]`` (group ``k`` = rows
    ``k*E .. k*E+E-1``) and returns each group's action under its own seed's actor, what
    :class:`~cps_bench.agents.common.BoundedMLP` of that seed returns (to float32 rounding).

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


@dataclasses.dataclass
class Single:
    """A seed's single-seed learner, built as its run builds it, and its RNG state then."""

    seed: int
    cfg: Any
    algo: Any
    rng: torch.Tensor


def build_single(cfg: Config, seed: int, algorithm: type[Algorithm], make_env) -> Single:
    """Seed ``seed``'s learner exactly as :func:`~cps_bench.agents.loop.train_loop` builds it.

    ``seed_everything(seed)``, the single-seed training env ``make_env(cfg_k)`` (it may draw
    from the global generators), then ``algorithm(cfg_k, env)``; the global torch RNG state
    after that is where the seed's own generator starts.
    """
    cfg_k = dataclasses.replace(cfg, seed=int(seed))
    seed_everything(cfg_k.seed)
    env = make_env(cfg_k)
    algo = algorithm(cfg_k, env)
    return Single(int(seed), cfg_k, algo, torch.get_rng_state())


def action_bounds(env) -> tuple[torch.Tensor, torch.Tensor]:
    spec = env.action_spec_unbatched
    return spec.space.low.clone(), spec.space.high.clone()


class StackedAlgorithm:
    """The seed-set counterpart of :class:`~cps_bench.agents.loop.Algorithm`.

    Built from the grouped env and the S single-seed learners (:func:`build_single`), whose
    initial networks it stacks. :meth:`update` learns from one collected batch of the
    grouped env and returns one loss dict per seed; :meth:`seed_policy` is seed ``k``'s
    deterministic actor in the single-seed form (what ``policy.pt`` stores).

    Args:
        cfg: the set's config (its ``seed`` is not used).
        env: the grouped training env (``S * train.num_envs`` episodes).
        singles: the seeds' learners, in the env's group order.
    """

    name: ClassVar[str]
    activation: ClassVar[str]
    act_fn: ClassVar[Callable]
    policy: nn.Module

    def __init__(self, cfg: Config, env, singles: list[Single]):
        self.cfg, self.algo, self.env = cfg, cfg.algo, env
        self.wrapper = controller_of(env)
        self.S = len(singles)
        self.seeds = [s.seed for s in singles]
        self.gens = SeedGenerators([s.rng for s in singles])
        self.low, self.high = action_bounds(singles[0].algo.env)

    def update(self, data: TensorDictBase, *, iteration: int, frames: int) -> list[dict]:
        raise NotImplementedError

    def ready_to_log(self, stats: list) -> bool:
        return True

    def metrics(self) -> dict[str, float]:
        return {}

    def actor_params(self) -> list[torch.Tensor]:
        """The stacked parameters of the actor's MLP (the deterministic policy's)."""
        raise NotImplementedError

    def state_dict(self) -> dict:
        raise NotImplementedError

    def load_state_dict(self, state: dict) -> None:
        raise NotImplementedError

    def deterministic_policy(self) -> TensorDictModule:
        """The S deterministic actors on a group-major ``"observation"`` ``[S*E, d]``."""
        act = {"tanh": torch.tanh, "relu": torch.relu}[self.activation]
        return stacked_policy(self.actor_params(), act, self.low, self.high)

    def seed_policy(self, k: int) -> TensorDictModule:
        """Seed ``k``'s deterministic actor, a single-seed ``BoundedMLP`` module."""
        p = self.actor_params()
        hidden = [int(w.shape[1]) for w in p[0:-2:2]]
        mlp = make_mlp(int(p[0].shape[2]), int(p[-2].shape[1]), hidden, self.activation)
        return deterministic_policy(unstack_mlp(p, k, mlp), self.low, self.high).eval()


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
