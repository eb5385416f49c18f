"""The controller wrapper: a transform that turns the agent's action into the plant input.

A wrapper sits on the action path (inverse): it updates its parameters with the
agent's action (gain or weight increments), computes ``u_k`` from the measurement and
hands it to the plant. On the observation path (forward) it builds the agent's
observation ``[z, parameters]`` with ``z = [y_meas, r, e, u_{k-1}]`` (and the extended
features) normalised online (frozen for evaluation); with ``controller.obs_clock=true`` also
the normalised time ``s_k = k/N`` (the paper's observation; off by default, so that a policy
cannot act on the clock). A baseline is the same wrapper driven by a zero action.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import Transform

from cps_bench.controllers.action_modes import ActionMap
from cps_bench.controllers.features import N_FEATURES, InnovationFeatures, make_features
from cps_bench.controllers.search import apply_tuning
from cps_bench.envs.plants import LinearModel, plant_class
from cps_bench.envs.state import FreshOnLoad, register_state, reset_mask
from cps_bench.envs.step import Component


@dataclass(frozen=True)
class BuildContext:
    """What a registered controller's builder receives from the assembly.

    Args:
        cfg: the full validated config (``cfg.controller`` is the controller's schema).
        num_envs: batch size.
        dtype: floating dtype.
        open_loop_env: ``open_loop_env(num_envs, *, seed, dtype)`` builds the configured
            plant and channel without attack, controller or reward (the input is the plant
            input ``u``), for controllers that identify a model before they run.
        closed_loop_env: ``closed_loop_env(cfg, num_envs, *, seeds)`` builds the training
            env of ``cfg`` (``train.attacks``, no reward) for a seed set, for controllers
            whose parameters are searched offline (:mod:`cps_bench.controllers.search`).
    """

    cfg: Any
    num_envs: int
    dtype: torch.dtype
    open_loop_env: Callable[..., Any]
    closed_loop_env: Callable[..., Any] | None = None

    @property
    def plant(self):
        """The configured plant's class (:class:`~cps_bench.envs.plants.Plant`)."""
        return plant_class(self.cfg.plant)

    @property
    def model(self) -> LinearModel:
        """The plant's nominal discrete linear model (what the controllers design with)."""
        return self.plant.nominal_model(self.cfg.plant)

    @property
    def bounds(self) -> dict:
        """``u_min``, ``u_max``, ``num_envs``, ``dtype``: the keyword arguments every wrapper takes."""
        p = self.cfg.plant
        return dict(u_min=p.u_min, u_max=p.u_max, num_envs=self.num_envs, dtype=self.dtype)


def tunable_from_config(cls, ctx: BuildContext):
    """``from_config`` of the wrappers whose parameters the agent tunes (PID, MPC)."""
    wrapper = cls(
        ctx.cfg.controller, Ts=ctx.cfg.plant.Ts, model=ctx.model, **cls.extra(ctx), **ctx.bounds
    )
    # DDPG with algo.obs_norm=sample normalises stored raw observations itself
    wrapper.emit_raw = getattr(ctx.cfg.algo, "obs_norm", None) == "sample"
    if ctx.cfg.detector.name != "none":  # the agent sees the detector's statistic (obs=extended)
        wrapper.observe_detector()
    apply_tuning(wrapper, ctx)  # controller.tuning=tuned | clock: the searched start
    return wrapper


class _PlainState:
    """Mixin: reassigning an existing plain attribute skips nn.Module's bookkeeping.

    For per-step bookkeeping that is not the episode's state (timings, caches, scratch
    tensors of one step): ``nn.Module.__setattr__`` costs microseconds per call, which adds
    up on the env's hot path. The state itself is in buffers (``self.st``).
    """

    def __setattr__(self, name, value):
        d = self.__dict__
        if name in d and not isinstance(value, nn.Module):
            d[name] = value
        else:
            super().__setattr__(name, value)


def controller_of(env) -> ControllerWrapper:
    """The controller wrapper inside an environment built by ``make_env``."""
    for t in getattr(env, "transform", ()):
        if isinstance(t, ControllerWrapper):
            return t
    raise ValueError("the environment has no controller wrapper")


class RunningNorm(_PlainState, nn.Module):
    """Running mean/variance of a feature vector, frozen on demand.

    Keeps the count and the float64 sums of ``x`` and ``x²`` (two reductions per update,
    cheap for any batch size). Works feature-major: :meth:`forward` takes ``x`` of shape
    ``[dim, N]`` (one column per sample), which keeps the reductions contiguous.

    Args:
        dim: feature dimension.
        eps: variance floor.
        clip: normalised values are clipped to ``[-clip, clip]``.
    """

    def __init__(self, dim: int, *, eps: float = 1e-6, clip: float = 10.0):
        super().__init__()
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("sum", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("sum_sq", torch.zeros(dim, dtype=torch.float64))
        self.eps, self.clip = eps, clip
        self.frozen = False
        self._n = 0.0  # python copy of count (no tensor sync on the hot path)
        self._loc: torch.Tensor | None = None  # cached [dim, 1] loc/scale in the data dtype
        self._scale: torch.Tensor | None = None

    def update(self, x: torch.Tensor) -> None:
        """Add the columns of ``x`` ([dim, N]) to the statistics."""
        n = x.shape[-1]
        if n == 0:
            return
        x = x.detach()
        # in place: ``self.sum += ...`` would also run nn.Module.__setattr__ on the buffer
        self.sum.add_(x.sum(-1, dtype=torch.float64))
        self.sum_sq.add_((x * x).sum(-1, dtype=torch.float64))
        self.count.add_(n)
        self._n += n
        self._loc = None

    @property
    def dim(self) -> int:
        """The feature dimension."""
        return int(self.sum.shape[-1])

    @property
    def mean(self) -> torch.Tensor:
        return self.sum / self.count.clamp(min=1.0)

    @property
    def std(self) -> torch.Tensor:
        var = (self.sum_sq / self.count.clamp(min=1.0) - self.mean.square()).clamp(min=0.0)
        return (var + self.eps).sqrt()

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        out = super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
        self.sync_count()
        return out

    def sync_count(self) -> None:
        """The python copy of the count from the buffer, the loc/scale cache dropped (after
        the buffers changed outside :meth:`update`: a loaded state)."""
        self._n = float(self.count)
        self._loc = None

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Update with the columns of ``x`` ([dim, N]; those in ``mask``) unless frozen; normalise."""
        if not self.frozen:
            self.update(x if mask is None else x[:, mask])
        return self.normalise(x)

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` ([dim, N]) normalised with the current statistics (no update)."""
        if self._n == 0:
            return x
        if self._loc is None or self._loc.dtype != x.dtype:
            # mean and std as the properties compute them, with the count as a python float
            n = max(self._n, 1.0)
            mean = self.sum / n
            var = (self.sum_sq / n - mean.square()).clamp(min=0.0)
            self._loc = mean.to(x.dtype).unsqueeze(-1)
            self._scale = (var + self.eps).sqrt().reciprocal().to(x.dtype).unsqueeze(-1)
        return ((x - self._loc) * self._scale).clamp(-self.clip, self.clip)


class GroupedRunningNorm(RunningNorm):
    """:class:`RunningNorm` with one set of statistics per group of episodes (several seeds).

    The batch of ``groups * per`` episodes is laid out by group (group ``k`` is columns
    ``k * per .. (k + 1) * per - 1``, as :class:`~cps_bench.envs.draws.GroupedDraws` lays out
    the episodes); each group's statistics are updated with its own columns only and
    normalise its own columns, exactly (bit for bit) as the single-seed :class:`RunningNorm`
    of a ``per``-episode environment does. Buffers: ``count`` ``[groups]``, ``sum`` and
    ``sum_sq`` ``[groups, dim]`` (float64). :meth:`group_state` / :meth:`load_group_state`
    read and write one group in the single-seed ``state_dict`` format (what ``policy.pt``
    stores as ``norm_state``); ``frozen`` freezes every group.

    Args:
        dim: feature dimension.
        groups: number of groups.
        per: episodes (columns) per group.
        eps: variance floor.
        clip: normalised values are clipped to ``[-clip, clip]``.
    """

    def __init__(self, dim: int, *, groups: int, per: int, eps: float = 1e-6, clip: float = 10.0):
        super().__init__(dim, eps=eps, clip=clip)
        self.groups, self.per = int(groups), int(per)
        G = self.groups
        self.count = torch.zeros(G, dtype=torch.float64)
        self.sum = torch.zeros(G, dim, dtype=torch.float64)
        self.sum_sq = torch.zeros(G, dim, dtype=torch.float64)
        self._ns = [0.0] * G  # python copies of count

    def _columns(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` ([dim, T * groups * per]) as ``[dim, T, groups, per]``."""
        if x.shape[-1] % (self.groups * self.per):
            raise ValueError(
                f"grouped normaliser: {x.shape[-1]} columns is not a multiple of the batch "
                f"{self.groups} groups x {self.per} episodes"
            )
        return x.reshape(x.shape[0], -1, self.groups, self.per)

    def update(self, x: torch.Tensor) -> None:
        """Add the columns of ``x`` ([dim, groups * per]) to their groups' statistics."""
        if x.shape[-1] != self.groups * self.per:
            raise ValueError(f"grouped normaliser: update needs {self.groups * self.per} columns")
        x = x.detach().reshape(x.shape[0], self.groups, self.per)
        self.sum.add_(x.sum(-1, dtype=torch.float64).T)  # in place (see RunningNorm.update)
        self.sum_sq.add_((x * x).sum(-1, dtype=torch.float64).T)
        self.count.add_(self.per)
        self._ns = [n + self.per for n in self._ns]
        self._n = min(self._ns)
        self._loc = None

    def _update_masked(self, x: torch.Tensor, mask: torch.Tensor) -> None:
        """Each group adds its own masked columns, as its single-seed normaliser would."""
        x = x.detach()
        for k in range(self.groups):
            cols = slice(k * self.per, (k + 1) * self.per)
            xk = x[:, cols][:, mask[cols]]
            n = xk.shape[-1]
            if n == 0:
                continue
            self.sum[k] += xk.sum(-1, dtype=torch.float64)
            self.sum_sq[k] += (xk * xk).sum(-1, dtype=torch.float64)
            self.count[k] += n
            self._ns[k] += n
        self._n = min(self._ns)
        self._loc = None

    @property
    def mean(self) -> torch.Tensor:
        """``[groups, dim]``."""
        return self.sum / self.count.clamp(min=1.0).unsqueeze(-1)

    @property
    def std(self) -> torch.Tensor:
        """``[groups, dim]``."""
        n = self.count.clamp(min=1.0).unsqueeze(-1)
        var = (self.sum_sq / n - self.mean.square()).clamp(min=0.0)
        return (var + self.eps).sqrt()

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        out = nn.Module._load_from_state_dict(self, state_dict, prefix, *args, **kwargs)
        self.sync_count()
        return out

    def sync_count(self) -> None:
        self._ns = [float(n) for n in self.count.tolist()]
        self._n = min(self._ns)
        self._loc = None

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Update each group with its columns of ``x`` (those in ``mask``) unless frozen; normalise."""
        if not self.frozen:
            if mask is None:
                self.update(x)
            else:
                self._update_masked(x, mask)
        return self.normalise(x)

    def normalise(self, x: torch.Tensor) -> torch.Tensor:
        """``x`` ([dim, T * groups * per], batch-major columns) normalised by group (no update)."""
        empty = [n == 0 for n in self._ns]
        if all(empty):
            return x
        self._fill_cache(x.dtype)
        x4 = self._columns(x)
        z = ((x4 - self._loc.unsqueeze(1)) * self._scale.unsqueeze(1)).clamp(-self.clip, self.clip)
        if any(empty):  # a group without statistics passes through, as RunningNorm does
            z = torch.where(torch.tensor(empty).reshape(1, 1, -1, 1), x4, z)
        return z.reshape(x.shape)

    def _fill_cache(self, dtype: torch.dtype) -> None:
        """loc/scale ``[dim, groups, 1]`` in ``dtype``, as :class:`RunningNorm` computes them."""
        if self._loc is None or self._loc.dtype != dtype:
            n = self.count.clamp(min=1.0).unsqueeze(-1)  # the counts _ns as float64
            mean = self.sum / n
            var = (self.sum_sq / n - mean.square()).clamp(min=0.0)
            self._loc = mean.to(dtype).T.unsqueeze(-1)
            self._scale = (var + self.eps).sqrt().reciprocal().to(dtype).T.unsqueeze(-1)

    def normalise_group(self, k: int, x: torch.Tensor) -> torch.Tensor:
        """``x`` ([dim, N], any N) normalised with group ``k``'s statistics (no update), as
        that group's single-seed :class:`RunningNorm` would (e.g. replayed samples of one seed)."""
        if self._ns[k] == 0:
            return x
        self._fill_cache(x.dtype)
        return ((x - self._loc[:, k]) * self._scale[:, k]).clamp(-self.clip, self.clip)

    def group_state(self, k: int) -> dict[str, torch.Tensor]:
        """Group ``k``'s statistics in the single-seed format (``RunningNorm.state_dict()``)."""
        return {
            "count": self.count[k].clone(),
            "sum": self.sum[k].clone(),
            "sum_sq": self.sum_sq[k].clone(),
        }

    def load_group_state(self, k: int, state: dict[str, torch.Tensor]) -> None:
        """Set group ``k``'s statistics from a single-seed ``norm_state``."""
        dim = self.dim
        if set(state) != {"count", "sum", "sum_sq"} or state["sum"].numel() != dim:
            raise ValueError(
                f"norm_state of group {k}: needs count, sum [{dim}], sum_sq [{dim}]; "
                f"got {sorted(state)} with sum {tuple(state.get('sum', torch.empty(0)).shape)}"
            )
        self.count[k] = state["count"].to(torch.float64).reshape(())
        self.sum[k] = state["sum"].to(torch.float64).reshape(dim)
        self.sum_sq[k] = state["sum_sq"].to(torch.float64).reshape(dim)
        self._ns[k] = float(self.count[k])
        self._n = min(self._ns)
        self._loc = None

    def group(self, k: int) -> RunningNorm:
        """A single-seed :class:`RunningNorm` holding a copy of group ``k``'s statistics."""
        norm = RunningNorm(self.dim, eps=self.eps, clip=self.clip)
        norm.load_state_dict(self.group_state(k))
        norm.frozen = self.frozen
        return norm


class ControllerWrapper(Component, FreshOnLoad, _PlainState, Transform):
    """Base class: parameters nudged by the action, a control law, the observation.

    Subclasses set ``param_names``, ``param_low``, ``param_high`` and the state buffer
    ``params`` ([B, P]) and implement :meth:`control` and :meth:`reset_state`. The
    per-episode state is in registered buffers, read and replaced through ``self.st``
    (:class:`~cps_bench.envs.state.BufferState`): ``st.u``, ``st.u_prev``, ``st.params`` and
    the subclass's own (``register_state(self, ...)``). The normaliser's frozen flag and
    the fallback count are the module's extra state, so ``state_dict`` holds it all.

    Args:
        action_scale: Δ, the action bound per parameter (``a ∈ [-Δ, Δ]``); an empty
            list gives a one-dimensional dummy action that is ignored (pure baselines).
        Ts: sampling time.
        u_min, u_max: input bounds.
        num_envs: batch size.
        dtype: floating dtype.
    """

    param_names: tuple[str, ...] = ()

    def __init__(
        self,
        *,
        action_scale: list[float],
        Ts: float,
        u_min: float,
        u_max: float,
        num_envs: int,
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__(
            in_keys=["y_meas"],
            out_keys=["observation"],
            in_keys_inv=["action"],
            out_keys_inv=["action"],
        )
        self.num_envs = B = int(num_envs)
        self.dtype = dtype
        self.Ts, self.u_min, self.u_max = float(Ts), float(u_min), float(u_max)
        self.action_dim = max(1, len(action_scale))
        self.tunable = len(action_scale) > 0
        scale = list(action_scale) if self.tunable else [0.0]
        self.register_buffer("action_high", torch.tensor(scale, dtype=dtype))
        self.norm = RunningNorm(4)
        self.action_map: ActionMap | None = None  # set by setup_learning
        self.features: InnovationFeatures | None = None  # controller.obs=extended
        self.param_init: torch.Tensor | None = None
        self.emit_raw = False  # also write "observation_raw" (normalised by the learner)
        self.observe_clock = False  # s_k in the observation (controller.obs_clock)
        self.detector_features = False  # obs=extended with a detector: its statistic and alarm
        self._det_rows: list[torch.Tensor] = []
        self.st = register_state(
            self, u_prev=torch.zeros(B, dtype=dtype), u=torch.zeros(B, dtype=dtype)
        )
        self.fallbacks = 0  # failed solves held at u_{k-1} (the MPC-based controllers)
        self.groups: tuple[int, int] | None = None  # (groups, per) of a seed set (set_groups)
        self.group_fallbacks: list[int] = []  # fallbacks per group
        self._no_params = torch.zeros(B, 0, dtype=dtype)
        self.last_compute_ns = 0  # wall time of the last control computation (whole batch)
        self.compute_ns_max = 0

    # -- to implement ------------------------------------------------------------------------
    def control(
        self, e: torch.Tensor, y_meas: torch.Tensor, r: torch.Tensor, action
    ) -> torch.Tensor:
        """Update the parameters with ``action`` and return ``u_k`` ([B])."""
        raise NotImplementedError

    def reset_state(self, mask: torch.Tensor, td: TensorDictBase) -> None:
        """Reset the per-episode state of the masked episodes (``td`` = reset output)."""
        raise NotImplementedError

    @classmethod
    def extra(cls, ctx: BuildContext) -> dict:
        """Keyword arguments of the constructor beyond config, ``Ts``, model and bounds."""
        return {}

    def setup_learning(
        self, cfg, *, init: torch.Tensor, driven: list[int], nominal: LinearModel
    ) -> None:
        """The action map (``cfg.action_mode``) and the observation (``cfg.obs``).

        Call after ``param_low``/``param_high`` are set. ``init`` is the fixed start,
        ``driven`` the parameters the log action modes set, ``nominal`` the model of the
        innovation feature.
        """
        self.param_init = init
        self.fixed_start = init  # the configured start (param_init may be a searched one)
        self.action_map = ActionMap(
            cfg.action_mode,
            init,
            self.param_low,
            self.param_high,
            action_scale=cfg.action_scale,
            driven=driven,
            residual_scale=cfg.residual_scale,
            revert=cfg.revert,
            num_envs=self.num_envs,
        )
        self.action_dim = self.action_map.action_dim
        self.action_high = self.action_map.high_action.clone()
        self.observe_clock = bool(cfg.obs_clock)
        if cfg.obs == "extended":
            self.features = make_features(nominal, num_envs=self.num_envs, dtype=self.dtype)
            self.norm = RunningNorm(4 + N_FEATURES + 1)

    def set_start(self, start: torch.Tensor) -> None:
        """Start every episode from ``start`` (``[P]``, or ``[B, P]`` one per episode) instead
        of the configured parameters: the fixed controller (zero action) holds it, the
        residual action acts around it."""
        start = start.to(self.dtype).clamp(self.param_low, self.param_high)
        self.param_init = start
        self.action_map.init = start
        self.st.params = start.expand(self.num_envs, -1).clone()

    def set_clock(self, clocks, per: int) -> None:
        """A schedule of the parameters in time (``controller.tuning=clock``): refused by a
        wrapper that has none."""
        raise ValueError(f"controller.tuning=clock is not available for {type(self).__name__}")

    def observe_detector(self) -> None:
        """With ``obs=extended``, add the detector's statistic ``S_k`` and alarm to the observation."""
        if self.features is not None and not self.detector_features:
            self.detector_features = True
            self.norm = RunningNorm(self.norm.dim + 2)

    def integral_state(self) -> torch.Tensor:
        """The controller's integral of the measured error, ``[B]`` (0 if it keeps none)."""
        integ = getattr(self.st, "integ", None)
        return self.st.u.new_zeros(self.num_envs) if integ is None else integ

    # -- parameters --------------------------------------------------------------------------
    @property
    def n_params(self) -> int:
        return len(self.param_names)

    def scaled_params(self) -> torch.Tensor:
        """The parameters scaled to [0, 1] by their bounds, ``[B, P]``."""
        if not self.n_params:
            return self.st.u.new_zeros(self.num_envs, 0)
        return (self.st.params - self.param_low) / (self.param_high - self.param_low)

    def param_features(self) -> torch.Tensor:
        """Parameters as observed, ``[B, P]``: scaled to [0, 1] (``obs=paper``) or, with
        ``obs=extended``, in log scale, ``log((θ + ε) / (θ_0 + ε))`` with ``ε`` = 1e-3 of
        the parameter's range (0 at the fixed start)."""
        if self.features is None or not self.n_params:
            return self.scaled_params()
        eps = 1e-3 * (self.param_high - self.param_low)
        return torch.log((self.st.params + eps) / (self.param_init + eps))

    # -- several seeds in one batch ---------------------------------------------------------
    def set_groups(self, per: int, seeds, ctx: BuildContext | None = None) -> None:
        """Make the batch ``len(seeds)`` groups of ``per`` episodes (one seed each).

        Group ``k`` is episodes ``k * per .. (k + 1) * per - 1``; it behaves as the
        single-seed wrapper of a ``per``-episode environment of run seed ``seeds[k]``: the
        observation normaliser keeps statistics per group (:class:`GroupedRunningNorm`),
        fallbacks are also counted per group (``group_fallbacks``) and a batched solver is
        chosen by the group's size. A wrapper whose construction depends on the run seed
        overrides this (``ctx`` is its build context). Call before the first reset.
        """
        groups, per = len(seeds), int(per)
        if groups * per != self.num_envs:
            raise ValueError(
                f"set_groups: {groups} seeds x {per} episodes != the batch {self.num_envs}"
            )
        old = self.norm
        self.norm = GroupedRunningNorm(old.dim, groups=groups, per=per, eps=old.eps, clip=old.clip)
        self.norm.frozen = old.frozen
        self.groups = (groups, per)
        self.group_fallbacks = [0] * groups
        if ctx is not None and self.action_map is not None:
            apply_tuning(self, ctx, seeds)  # each seed's searched start and schedule

    @property
    def group_size(self) -> int:
        """Episodes per seed: ``per`` of a seed set, else the batch size."""
        return self.num_envs if self.groups is None else self.groups[1]

    def count_fallbacks(self, ok: torch.Tensor) -> None:
        """Add the failed solves (``~ok``, [B] bool) to ``fallbacks`` (and per group)."""
        bad = ~ok
        self.fallbacks += int(bad.sum())
        if self.groups is not None:
            per_group = bad.reshape(self.groups).sum(1).tolist()
            self.group_fallbacks = [a + b for a, b in zip(self.group_fallbacks, per_group)]

    def freeze_norm(self, frozen: bool = True) -> None:
        """Freeze (evaluation) or unfreeze (training) the observation normalisation."""
        self.norm.frozen = frozen

    def get_extra_state(self) -> dict:
        out = {"norm_frozen": bool(self.norm.frozen), "fallbacks": int(self.fallbacks)}
        if self.groups is not None:
            out["group_fallbacks"] = list(self.group_fallbacks)
        return out

    def set_extra_state(self, state: dict) -> None:
        self.norm.frozen = bool(state["norm_frozen"])
        self.fallbacks = int(state["fallbacks"])
        if self.groups is not None:
            self.group_fallbacks = [int(n) for n in state["group_fallbacks"]]

    # -- specs -------------------------------------------------------------------------------
    @property
    def obs_dim(self) -> int:
        return self.norm.dim + self.n_params + int(self.observe_clock)

    def transform_action_spec(self, action_spec: Composite) -> Composite:
        B = self.num_envs
        high = self.action_high.expand(B, self.action_dim)
        action_spec["action"] = Bounded(-high, high, (B, self.action_dim), dtype=self.dtype)
        return action_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        B = self.num_envs
        observation_spec["observation"] = Unbounded((B, self.obs_dim), dtype=self.dtype)
        if self.emit_raw:
            observation_spec["observation_raw"] = Unbounded((B, self.obs_dim), dtype=self.dtype)
        observation_spec["controller"] = Composite(
            u=Unbounded((B,), dtype=self.dtype),
            params=Unbounded((B, self.n_params), dtype=self.dtype),
            shape=(B,),
        )
        return observation_spec

    # -- the two paths -----------------------------------------------------------------------
    def command(
        self, y: torch.Tensor, r: torch.Tensor, action: torch.Tensor | None
    ) -> torch.Tensor:
        """``u_k`` ([B]) from the measurement ``y`` and reference ``r`` of step ``k`` and the
        agent's ``action`` (``None`` for a wrapper that is not tuned); times the control
        computation and moves ``u`` to ``u_prev``."""
        t0 = time.perf_counter_ns()
        u = self.control(r - y, y, r, action)
        self.last_compute_ns = dt = time.perf_counter_ns() - t0
        if dt > self.compute_ns_max:
            self.compute_ns_max = dt
        st = self.st
        st.u_prev, st.u = st.u, u
        return u

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action") if self.tunable else None
        u = self.command(self.measurement(tensordict), tensordict.get(("ref", "r")), action)
        tensordict.set("action", u.unsqueeze(-1))
        return tensordict

    def measurement(self, tensordict: TensorDictBase) -> torch.Tensor:
        """What the control law acts on: ``y_meas`` (the oracle reads the true output)."""
        return tensordict.get("y_meas")

    def raw_features(self, y_meas, r, mask: torch.Tensor | None = None) -> torch.Tensor:
        """The features the norm acts on, feature-major ``[4 (+5), B]``: ``z = (y_meas, r, e,
        u_{k-1})``, with ``obs=extended`` also ``(ν, mean |ν|, mean ν², h, I)`` and, with a
        detector (:meth:`observe_detector`), its statistic and alarm ``(S, alarm)``."""
        u = self.st.u
        rows = [y_meas, r, r - y_meas, u]
        if self.features is not None:
            if mask is None:
                f = self.features.step(y_meas, u)
            else:
                f = self.features.reset(mask, y_meas)
            rows += [*f.unbind(0), self.integral_state()]
            if self.detector_features:
                rows += self._det_rows
        return torch.stack(rows)

    def observation(self, y_meas, r, s, mask: torch.Tensor | None = None) -> torch.Tensor:
        """``[z (normalised), parameters (scaled)(, s_k)]``, ``[B, obs_dim]``."""
        raw = self.raw_features(y_meas, r, mask)
        z = self.norm(raw, mask)
        tail = [s.unsqueeze(0)] if self.observe_clock else []
        if self.n_params:
            tail.insert(0, self.param_features().T)
        if self.emit_raw:
            self._raw = torch.cat([raw, *tail]).T
        return torch.cat([z, *tail]).T  # a transposed view: no copy

    def normalise_raw(self, raw: torch.Tensor, group: int | None = None) -> torch.Tensor:
        """``"observation_raw"`` rows (``[..., obs_dim]``) normalised with the statistics now.

        With a seed set (:meth:`set_groups`), ``group=k`` normalises rows of seed ``k`` only
        (any number); without it the rows must be whole batches, batch-major.
        """
        n = self.norm.dim
        flat = raw.reshape(-1, raw.shape[-1])
        if group is not None:
            z = self.norm.normalise_group(group, flat[:, :n].T).T
        else:
            z = self.norm.normalise(flat[:, :n].T).T
        return torch.cat((z, flat[:, n:]), -1).reshape(raw.shape)

    def observed(self, y, r, s, mask: torch.Tensor | None = None) -> dict:
        """The wrapper's output entries for measurement ``y``, reference ``r`` and ``s_k``:
        ``{"observation", ("observation_raw"), "controller": {"u", "params"}}``."""
        st = self.st
        out = {"observation": self.observation(y, r, s, mask)}
        if self.emit_raw:
            out["observation_raw"] = self._raw
        out["controller"] = {"u": st.u, "params": st.params if self.n_params else self._no_params}
        return out

    def _observe(self, td: TensorDictBase, mask: torch.Tensor | None = None) -> TensorDictBase:
        y = td.get("y_meas")
        if self.detector_features:
            alarm = td.get(("detector", "alarm"))
            self._det_rows = [td.get(("detector", "stat")), alarm.to(y.dtype)]
        out = self.observed(y, td.get(("ref", "r")), td.get(("ref", "s")), mask)
        controller = out.pop("controller")
        for key, value in out.items():
            td.set(key, value)
        for key, value in controller.items():
            td.set(("controller", key), value)
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._observe(next_tensordict)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        mask = reset_mask(tensordict, self.num_envs)
        st = self.st
        st.u = torch.where(mask, 0.0, st.u)
        st.u_prev = torch.where(mask, 0.0, st.u_prev)
        if self.action_map is not None:
            self.action_map.reset(mask)
        self.reset_state(mask, tensordict_reset)
        return self._observe(tensordict_reset, mask)
