"""The RL-PID task written as plain numpy: what a stable-baselines3 user would write instead.

The same dynamics as ``make_env(cfg, n, attacks=cfg.train.attacks)`` with
``controller=pid`` (LPV plant -> lossy channel -> attack mix -> RL-PID law -> reward,
observation normalised online), written for the speed benchmarks without TorchRL,
TensorDicts or torch:

* :class:`CPSKernel` - the batched step on numpy arrays ``[B]`` (all episodes in lockstep,
  they all last ``episode.steps`` steps);
* :class:`NumpyRLPIDEnv` - a ``gymnasium.Env`` of one episode (the kernel with ``B = 1``),
  what one puts in SB3's ``DummyVecEnv``;
* :class:`NumpyRLPIDVecEnv` - an SB3 ``VecEnv`` stepping all episodes with one kernel call.

Random numbers come from a draw source with the same interface as
``cps_bench.envs.draws.Draws`` (``uniform/normal/integers(name, ...)``), drawn in the same
order per stream, so ``tests/test_numpy_env.py`` can feed both implementations the same
numbers and compare the trajectories. Only the sensor-side attack and the ``pid``
controller are written here (the benchmark task); everything else raises.
"""

from __future__ import annotations

import math

import gymnasium
import numpy as np
from gymnasium import spaces

ATTACKS = ("none", "drift", "noise", "dos", "fdi")
# overrides that make make_env's RL-PID the task this module replicates: the paper's setup
# (incremented gains, the paper's observation and reward; cps_bench's defaults differ)
PAPER_TASK = [
    "episode.reference=paper",  # the paper's reference step, no load, the clock observed
    "disturbance=none",
    "controller.obs_clock=true",
    "controller.action_mode=increment",
    "controller.obs=paper",
    "reward.shaping_gamma=1.0",
    "reward.cost=0.0",
    "reward.du_penalty=abs",
    "attack.timing=fixed",  # the attack window [start, end) of every episode
    "train.magnitudes=nominal",  # attack.rate/gain/bias, not drawn per episode
]


class NumpyDraws:
    """Random numbers from one ``numpy.random.Generator`` (the stream names are ignored).

    ``dtype`` is the floating dtype of the uniform and normal draws (float64 or float32).
    """

    def __init__(self, seed: int = 0, dtype="float64"):
        self.rng = np.random.default_rng(seed)
        self.dtype = np.dtype(dtype)

    def seed(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)

    def uniform(self, name: str, shape) -> np.ndarray:
        return self.rng.random(shape, dtype=self.dtype)

    def normal(self, name: str, shape) -> np.ndarray:
        return self.rng.standard_normal(shape, dtype=self.dtype)

    def integers(self, name: str, high: int, shape) -> np.ndarray:
        return self.rng.integers(0, high, shape)


def _reference(n: int, Ts: float, times, values) -> np.ndarray:
    t = np.arange(n + 1) * Ts
    idx = np.searchsorted(np.asarray(times, dtype=float), t + 1e-9, side="right") - 1
    return np.asarray(values, dtype=float)[idx]


class CPSKernel:
    """One batched step of plant, channel, attack, PID law, observation and reward.

    Args:
        cfg: a validated ``cps_bench`` config (``controller=pid``, ``attack.target=sensor``).
        num_envs: batch size B.
        attacks: attack types, one drawn per episode at each reset.
        draws: random source (default :class:`NumpyDraws` of ``cfg.seed`` and ``dtype``).
        dtype: floating dtype of the state and arithmetic (``float64``, or ``float32`` as
            ``make_env``'s default); the normaliser's sums are float64 either way, as in
            ``RunningNorm``.
    """

    def __init__(self, cfg, num_envs: int, attacks=None, draws=None, dtype="float64"):
        p, ch, at, c, rw = cfg.plant, cfg.channel, cfg.attack, cfg.controller, cfg.reward
        if c.name != "pid" or at.target != "sensor":
            raise ValueError("the numpy env implements controller=pid, attack.target=sensor")
        self.cfg, self.B = cfg, int(num_envs)
        self.dt = dt = np.dtype(dtype)
        self.draws = draws if draws is not None else NumpyDraws(cfg.seed, dt)
        self.types = list(attacks if attacks is not None else [at.name])
        self.N = N = int(cfg.episode.steps)
        self.r_tab = _reference(N, p.Ts, cfg.episode.ref_times, cfg.episode.ref_values).astype(dt)
        self.s_tab = (np.arange(N + 1) / N).astype(dt)
        self.k_a, self.k_b = round(at.start * N), round(at.end * N)
        self.S = int(ch.max_delay) + 1
        k_all = np.arange(N + 1)
        bias = ch.drift_rate * np.maximum(k_all - round(ch.drift_start * N), 0)
        self.bias_tab = bias.astype(dt)
        self.lo, self.hi = np.asarray(c.gains_min, dt), np.asarray(c.gains_max, dt)
        self.gains0 = np.clip(np.asarray(c.gains_init, dt), self.lo, self.hi)
        self.action_high = np.asarray(c.action_scale, dt)
        self.p, self.ch, self.at, self.c, self.rw = p, ch, at, c, rw
        self.norm_n, self.norm_sum, self.norm_sq = 0.0, np.zeros(4), np.zeros(4)
        self.frozen = False

    # -- pieces --------------------------------------------------------------------------
    def _measure(self, y: np.ndarray) -> np.ndarray:
        """Channel: send ``y`` at step ``self.k``; the newest packet received, plus drift."""
        ch, B, S, d = self.ch, self.B, self.S, self.draws
        if not ch.enabled:
            return y
        noise = d.normal("channel.noise", (B,))
        drop = d.uniform("channel.drop", (B,))
        delay = d.integers("channel.delay", S, (B,))
        now = self.k % S
        row = np.where(drop < ch.p_drop, S, (now + delay) % S)
        cols = np.arange(B)
        self.pend_val[row, cols] = y + ch.noise_std * noise
        self.pend_idx[row, cols] = self.k
        cand_idx, cand_val = self.pend_idx[now].copy(), self.pend_val[now].copy()
        self.pend_idx[now] = -1
        fresh = cand_idx > self.last_idx
        self.last_val = np.where(fresh, cand_val, self.last_val)
        self.last_idx = np.where(fresh, cand_idx, self.last_idx)
        return self.last_val + self.bias_tab[min(self.k, self.N)]

    def _attack(self, v: np.ndarray) -> np.ndarray:
        k = self.k
        if k == self.k_a:
            self.hold = v.copy()
        noise = self.draws.normal("attack.noise.n", (self.B,)) if "noise" in self.types else 0.0
        if not self.k_a <= k < self.k_b:
            return v
        shift = self.c_drift * (k - self.k_a) + self.c_fdi + self.c_noise * noise
        return np.where(self.dos, self.hold, v + shift)

    def _observe(self) -> np.ndarray:
        r = self.r_tab[self.k]
        z = np.stack((self.y_meas, np.full(self.B, r), r - self.y_meas, self.u))  # [4, B]
        if not self.frozen:
            self.norm_n += self.B
            self.norm_sum += z.sum(1, dtype=np.float64)
            self.norm_sq += (z * z).sum(1, dtype=np.float64)
        mean = self.norm_sum / self.norm_n
        std = np.sqrt(np.maximum(self.norm_sq / self.norm_n - mean * mean, 0.0) + 1e-6)
        loc, scale = mean.astype(self.dt)[:, None], std.astype(self.dt)[:, None]
        z = np.clip((z - loc) / scale, -10.0, 10.0)
        gains = (self.gains - self.lo) / (self.hi - self.lo)
        return np.concatenate((z.T, gains, np.full((self.B, 1), self.s_tab[self.k])), axis=1)

    # -- API -----------------------------------------------------------------------------
    def reset(self) -> np.ndarray:
        """Start B new episodes; returns the observations ``[B, 8]``."""
        p, B, d = self.p, self.B, self.draws
        if p.tau_schedule == "sinusoid":
            self.phase = 2.0 * math.pi * d.uniform("plant.phase", (B,))
        else:
            self.tau = p.tau_mean + p.tau_std * (2.0 * d.uniform("plant.xi", (B,)) - 1.0)
        dt = self.dt
        self.k, self.x = 0, np.full(B, float(p.x0), dtype=dt)
        self.pend_val = np.zeros((self.S + 1, B), dtype=dt)
        self.pend_idx = np.full((self.S + 1, B), -1)
        self.last_val, self.last_idx = self.x.copy(), np.full(B, -1)
        y_meas = self._measure(self.x)
        if len(self.types) > 1:
            ids = np.asarray(self.types)[d.integers("attack.type", len(self.types), (B,))]
        else:
            ids = np.full(B, self.types[0])
        at = self.at
        self.c_drift = ((ids == "drift") * (at.rate * p.Ts)).astype(dt)
        self.c_noise = ((ids == "noise") * (at.gain * self.ch.noise_std)).astype(dt)
        self.c_fdi = ((ids == "fdi") * at.bias).astype(dt)
        self.dos, self.attack_id = ids == "dos", ids
        self.hold = np.zeros(B, dtype=dt)
        self.y_meas = self._attack(y_meas)
        self.u = np.zeros(B, dtype=dt)
        self.gains = np.tile(self.gains0, (B, 1))
        self.integ, self.deriv = np.zeros(B, dtype=dt), np.zeros(B, dtype=dt)
        self.e_prev = self.r_tab[0] - self.y_meas
        rw = self.rw
        self.r_integ = np.clip(self.e_prev * p.Ts, -rw.i_max, rw.i_max)
        return self._observe()

    def step(self, action: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """Apply the gain increments ``action`` ``[B, 3]``; ``(obs, reward, last step)``."""
        p, c, rw = self.p, self.c, self.rw
        Ts = p.Ts
        # RL-PID law on the measurement
        e = self.r_tab[self.k] - self.y_meas
        self.gains = np.clip(self.gains + action, self.lo, self.hi)
        self.integ = np.clip(self.integ + e * Ts, -c.i_max, c.i_max)
        self.deriv = (1.0 - c.alpha_d) * self.deriv + (c.alpha_d / Ts) * (e - self.e_prev)
        g = self.gains
        u = np.clip(g[:, 0] * e + g[:, 1] * self.integ + g[:, 2] * self.deriv, p.u_min, p.u_max)
        self.e_prev, u_prev, self.u = e, self.u, u
        # plant
        if p.tau_schedule == "sinusoid":
            w = 2.0 * math.pi * Ts / p.tau_period
            tau = p.tau_mean + p.tau_std * np.sin(w * self.k + self.phase)
        else:
            tau = self.tau
        self.x = (1.0 - Ts / tau) * self.x + (Ts * p.K / tau) * u
        self.k += 1
        # channel, attack, observation
        self.y_meas = self._attack(self._measure(self.x))
        obs = self._observe()
        # reward
        e_next = self.r_tab[self.k] - self.y_meas
        integ = np.clip(self.r_integ + e_next * Ts, -rw.i_max, rw.i_max)
        rew = _perf(rw, e_next, e, integ, self.r_integ)
        rew = rew - rw.beta_du * np.abs(u - u_prev) - rw.gamma_u * u * u
        self.r_integ = integ
        last = self.k >= self.N
        if last:
            p_obs = np.maximum(1.0 - np.minimum(np.abs(e_next) / rw.e_max, 1.0), 0.0)
            rew = rew + rw.r_fail + (rw.r_win - rw.r_fail) * p_obs
        return obs, rew, last


def _perf(rw, e, e_prev, integ, integ_prev) -> np.ndarray:
    if rw.name == "exp":
        return -(np.exp(rw.alpha * np.abs(e)) - 1.0)
    if rw.name == "pro":
        return rw.kappa * (e_prev * e_prev - e * e)
    if rw.name == "lya":
        v_prev = e_prev * e_prev + rw.lambda_i * integ_prev * integ_prev
        return rw.kappa * (v_prev - e * e - rw.lambda_i * integ * integ)
    return -rw.alpha_err * np.abs(e)


def _spaces(kernel: CPSKernel) -> tuple[spaces.Box, spaces.Box]:
    high = kernel.action_high.astype(np.float32)
    act = spaces.Box(-high, high, dtype=np.float32)
    low = np.array([-10.0] * 4 + [0.0] * 4, dtype=np.float32)
    obs = spaces.Box(low, np.array([10.0] * 4 + [1.0] * 4, dtype=np.float32), dtype=np.float32)
    return act, obs


class NumpyRLPIDEnv(gymnasium.Env):
    """One RL-PID episode as a ``gymnasium.Env`` (float32 observations, ``Box(-Δ, Δ)`` actions).

    The last step of an episode is reported ``terminated`` when ``time_limit_terminal``
    (what cps_bench's trainers do with ``algo.time_limit_terminal=true``), else
    ``truncated``. ``reset(seed=s)`` re-seeds the draws and clears the normaliser.
    """

    metadata: dict = {"render_modes": []}

    def __init__(self, cfg, *, attacks=None, seed: int = 0, time_limit_terminal: bool = True):
        super().__init__()
        types = list(cfg.train.attacks) if attacks is None else list(attacks)
        self.kernel = CPSKernel(cfg, 1, types, NumpyDraws(seed))
        self.action_space, self.observation_space = _spaces(self.kernel)
        self.time_limit_terminal = time_limit_terminal

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        kern = self.kernel
        if seed is not None:
            kern.draws.seed(seed)
            kern.norm_n, kern.norm_sum, kern.norm_sq = 0.0, np.zeros(4), np.zeros(4)
        return kern.reset()[0].astype(np.float32), {}

    def step(self, action):
        obs, rew, last = self.kernel.step(np.asarray(action, dtype=float).reshape(1, -1))
        term = last and self.time_limit_terminal
        return obs[0].astype(np.float32), float(rew[0]), term, last and not term, {}


def make_vec_env(cfg, num_envs: int, *, seed: int = 0, time_limit_terminal: bool = True):
    """SB3 ``VecEnv`` stepping ``num_envs`` episodes with one :class:`CPSKernel` call."""
    from stable_baselines3.common.vec_env import VecEnv

    class NumpyRLPIDVecEnv(VecEnv):
        def __init__(self):
            self.kernel = CPSKernel(cfg, num_envs, list(cfg.train.attacks), NumpyDraws(seed))
            act, obs = _spaces(self.kernel)
            self.render_mode = None
            super().__init__(num_envs, obs, act)
            self._actions = None

        def reset(self):
            return self.kernel.reset().astype(np.float32)

        def step_async(self, actions):
            self._actions = np.asarray(actions, dtype=float)

        def step_wait(self):
            obs, rew, last = self.kernel.step(self._actions)
            obs = obs.astype(np.float32)
            done = np.full(self.num_envs, last)
            infos = [{} for _ in range(self.num_envs)]
            if last:
                for i, info in enumerate(infos):
                    info["terminal_observation"] = obs[i]
                    info["TimeLimit.truncated"] = not time_limit_terminal
                obs = self.reset()
            return obs, rew.astype(np.float32), done, infos

        def close(self):
            pass

        def get_attr(self, attr_name, indices=None):
            return [getattr(self, attr_name)] * self.num_envs

        def set_attr(self, attr_name, value, indices=None):
            setattr(self, attr_name, value)

        def env_method(self, method_name, *args, indices=None, **kwargs):
            return [getattr(self, method_name)(*args, **kwargs)]

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * self.num_envs

    return NumpyRLPIDVecEnv()
