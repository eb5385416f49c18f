"""The first-order LPV plant (docs/model.md, Plant) as a batched TorchRL environment."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from cps_bench.config import EpisodeConfig, PlantConfig
from cps_bench.envs.draws import Draws
from cps_bench.envs.reference import normalised_time, reference_table
from cps_bench.envs.state import FreshOnLoad, register_state, reset_mask


class LPVPlant(FreshOnLoad, EnvBase):
    """``x_{k+1} = (1 - Ts/τ_k) x_k + (Ts K/τ_k) sat(u_k)``, ``y_k = x_k``, batched.

    The action is the plant input ``u`` (shape ``[num_envs, 1]``); it is saturated to
    ``[u_min, u_max]`` before it acts. τ is drawn per episode (``τ̄ + σ_τ ξ``, ξ ~ U[-1, 1])
    or follows ``τ̄ + σ_τ sin(2π k Ts / T_τ + φ)`` with φ per episode. Episodes are
    truncated after ``episode.steps`` steps.

    Output keys: ``("plant", "y")`` true output, ``("plant", "tau")`` the τ that acts
    on the next input, ``("plant", "u")`` the saturated input of the step that led
    here (0 after a reset), ``("plant", "k")`` step index, ``("ref", "r")`` reference,
    ``("ref", "s")`` normalised time ``k/N``.

    Args:
        plant: plant parameters.
        episode: episode length and reference schedule.
        num_envs: number of parallel episodes (the batch size).
        draws: source of randomness (shared with the other components).
        dtype: floating dtype.

    Example:
        >>> from cps_bench.config import PlantConfig, EpisodeConfig
        >>> env = LPVPlant(PlantConfig(), EpisodeConfig(), num_envs=4)
        >>> env.rollout(3)["next", "plant", "y"].shape
        torch.Size([4, 3])
    """

    def __init__(
        self,
        plant: PlantConfig,
        episode: EpisodeConfig,
        *,
        num_envs: int,
        draws: Draws | None = None,
        dtype: torch.dtype = torch.float32,
        device: str | torch.device = "cpu",
    ):
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.cfg = plant
        self.n_steps = int(episode.steps)
        self.num_envs = int(num_envs)
        self.dtype = dtype
        self.draws = draws if draws is not None else Draws(0, dtype=dtype, device=device)
        self.r_table = reference_table(
            self.n_steps, plant.Ts, list(episode.ref_times), list(episode.ref_values), dtype=dtype
        )
        self.s_table = normalised_time(self.n_steps, dtype=dtype)
        B = self.num_envs
        # per-episode state: buffers replaced at every step (never mutated in place, so
        # tensors handed out in a tensordict stay valid); the generator's state is the
        # module's extra state (the draws are shared by every component of the env)
        self.st = register_state(
            self,
            x=torch.full((B,), float(plant.x0), dtype=dtype),
            k=torch.zeros(B, dtype=torch.int64),
            tau_ep=torch.full((B,), float(plant.tau_mean), dtype=dtype),  # episode draw
            phase=torch.zeros(B, dtype=dtype),  # sinusoid phase
        )
        self._omega = 2.0 * math.pi * plant.Ts / plant.tau_period
        self._make_spec()

    # -- specs -------------------------------------------------------------------------------
    def _make_spec(self) -> None:
        B, dt, N = self.num_envs, self.dtype, self.n_steps
        self.observation_spec = Composite(
            plant=Composite(
                y=Unbounded((B,), dtype=dt),
                tau=Unbounded((B,), dtype=dt),
                u=Unbounded((B,), dtype=dt),
                k=Bounded(0, N, (B,), dtype=torch.int64),
                shape=(B,),
            ),
            ref=Composite(
                r=Unbounded((B,), dtype=dt),
                s=Bounded(0.0, 1.0, (B,), dtype=dt),
                shape=(B,),
            ),
            shape=(B,),
        )
        self.action_spec = Bounded(self.cfg.u_min, self.cfg.u_max, (B, 1), dtype=dt)
        self.reward_spec = Unbounded((B, 1), dtype=dt)
        self.done_spec = Composite(
            done=Categorical(2, (B, 1), dtype=torch.bool),
            terminated=Categorical(2, (B, 1), dtype=torch.bool),
            truncated=Categorical(2, (B, 1), dtype=torch.bool),
            shape=(B,),
        )

    # -- dynamics ----------------------------------------------------------------------------
    def tau_at(self, k: torch.Tensor) -> torch.Tensor:
        """τ_k for every episode at step index ``k`` ([B] int64)."""
        if self.cfg.tau_schedule == "sinusoid":
            return self.cfg.tau_mean + self.cfg.tau_std * torch.sin(
                self._omega * k.to(self.dtype) + self.st.phase
            )
        return self.st.tau_ep

    def _output(self, u: torch.Tensor, tau: torch.Tensor) -> dict:
        k = self.st.k
        kk = k.clamp(max=self.n_steps)
        r, s = self.r_table.index_select(0, kk), self.s_table.index_select(0, kk)
        return {
            "plant": self._td({"y": self.st.x, "tau": tau, "u": u, "k": k}),
            "ref": self._td({"r": r, "s": s}),
        }

    def _td(self, source: dict) -> TensorDict:
        """A TensorDict of the batch shape without re-validating tensors built here.

        Every entry is a fresh ``[B]`` / ``[B, 1]`` tensor of this env's device and dtype
        (the specs say so), so the checks of ``TensorDict(...)`` are skipped on the hot path.
        """
        return TensorDict._new_unsafe(source, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        B, cfg, st = self.num_envs, self.cfg, self.st
        mask = reset_mask(tensordict, B)
        if cfg.tau_schedule == "sinusoid":
            phase = 2.0 * math.pi * self.draws.uniform("plant.phase", (B,))
            st.phase = torch.where(mask, phase, st.phase)
        else:
            xi = 2.0 * self.draws.uniform("plant.xi", (B,)) - 1.0
            st.tau_ep = torch.where(mask, cfg.tau_mean + cfg.tau_std * xi, st.tau_ep)
        st.x = torch.where(mask, torch.full_like(st.x, cfg.x0), st.x)
        st.k = torch.where(mask, torch.zeros_like(st.k), st.k)
        zeros = torch.zeros((B, 1), dtype=torch.bool)
        out = self._output(torch.zeros_like(st.x), self.tau_at(st.k))
        out.update(done=zeros, terminated=zeros, truncated=zeros.clone())
        return self._td(out)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg, st = self.cfg, self.st
        u = tensordict.get("action").reshape(self.num_envs).clamp(cfg.u_min, cfg.u_max)
        tau = self.tau_at(st.k)
        st.x = (1.0 - cfg.Ts / tau) * st.x + (cfg.Ts * cfg.K / tau) * u
        st.k = st.k + 1
        truncated = (st.k >= self.n_steps).unsqueeze(-1)
        out = self._output(u, self.tau_at(st.k))
        out.update(
            reward=torch.zeros((self.num_envs, 1), dtype=self.dtype),
            done=truncated,
            terminated=torch.zeros_like(truncated),
            truncated=truncated.clone(),
        )
        return self._td(out)

    def get_extra_state(self) -> dict:
        return {"draws": self.draws.get_state()}

    def set_extra_state(self, state: dict) -> None:
        self.draws.set_state(state["draws"])

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.draws.seed(seed)
