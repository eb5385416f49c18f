"""The numpy benchmark env (experiments/numpy_env.py) simulates what make_env simulates.

Both are fed the same random numbers (one scripted stream per name) and the same
actions; observations, rewards and measurements must agree to float tolerance over
more than one episode (the reset in between included).
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from experiments.numpy_env import PAPER_TASK, CPSKernel, NumpyRLPIDEnv, make_vec_env
from tests.oracle import ScriptedDraws, make_streams

ALL = ["none", "drift", "noise", "dos", "fdi"]


class NumpyScripted:
    """The numpy side of :class:`ScriptedDraws`: the same rows per stream, in call order."""

    def __init__(self, streams):
        self.streams = {k: v.numpy() for k, v in streams.items()}
        self.calls: dict[str, int] = {}

    def _next(self, name, shape):
        i = self.calls.get(name, 0)
        self.calls[name] = i + 1
        return self.streams[name][i].reshape(shape)

    def uniform(self, name, shape):
        return self._next(name, shape).astype(float)

    normal = uniform

    def integers(self, name, high, shape):
        v = self._next(name, shape).astype(np.int64)
        assert v.max() < high
        return v


CASES = [
    ([], ALL, 6),
    (["reward=exp", "plant.tau_schedule=sinusoid"], ALL, 4),
    (["reward=pro", "channel.max_delay=0", "attack.start=0.35", "attack.end=0.6"], ["dos"], 3),
    (["reward=lin", "channel=ideal", "attack.start=0.4"], ["noise", "fdi", "drift"], 3),
]


@pytest.mark.parametrize("overrides,types,B", CASES)
def test_same_draws_same_trajectory(overrides, types, B):
    N, extra = 60, 25  # one whole episode, the reset, and part of the next
    cfg = load(["controller=pid", *overrides, f"episode.steps={N}", *PAPER_TASK])
    streams = make_streams(
        2 * N + 4, B, max_delay=cfg.channel.max_delay, n_types=len(types), seed=B
    )
    env = make_env(cfg, B, attacks=types, dtype=torch.float64, draws=ScriptedDraws(streams))
    kern = CPSKernel(cfg, B, types, NumpyScripted(streams))
    g = np.random.default_rng(3)
    high = np.asarray(cfg.controller.action_scale)
    td = env.reset()
    obs = kern.reset()
    np.testing.assert_allclose(obs, td["observation"].numpy(), rtol=1e-9, atol=1e-9)
    steps = 0
    for t in range(N + extra):
        a = g.uniform(-1.5, 1.5, (B, 3)) * high  # beyond the bounds too: the spec clips
        a_in = np.clip(a, -high, high)
        td["action"] = torch.from_numpy(a_in)
        out, td = env.step_and_maybe_reset(td)
        obs, rew, last = kern.step(a_in)
        nxt = out["next"]
        np.testing.assert_allclose(rew, nxt["reward"].numpy()[:, 0], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(obs, nxt["observation"].numpy(), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(kern.y_meas, nxt["y_meas"].numpy(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(kern.x, nxt["plant", "y"].numpy(), rtol=0, atol=1e-12)
        assert last == bool(nxt["done"].all()) == (t == N - 1)
        if last:
            obs = kern.reset()
            np.testing.assert_allclose(obs, td["observation"].numpy(), rtol=1e-9, atol=1e-9)
            assert list(kern.attack_id) == [ALL[int(i)] for i in td["attack", "id"]]
        steps += 1
    assert steps == N + extra


def test_gym_and_vec_env_step_the_kernel():
    cfg = load(["controller=pid", "episode.steps=20", *PAPER_TASK])
    gym_env = NumpyRLPIDEnv(cfg, seed=5)
    from gymnasium.utils.env_checker import check_env

    check_env(gym_env, skip_render_check=True)
    obs, _ = gym_env.reset(seed=5)
    ref = CPSKernel(cfg, 1, list(cfg.train.attacks))
    ref.draws.seed(5)
    np.testing.assert_allclose(obs, ref.reset()[0].astype(np.float32))
    a = np.array([0.05, -0.02, 0.01], dtype=np.float32)
    for t in range(20):
        obs, rew, term, trunc, _ = gym_env.step(a)
        r_obs, r_rew, last = ref.step(a.astype(float)[None])
        np.testing.assert_allclose(obs, r_obs[0].astype(np.float32))
        assert rew == pytest.approx(float(r_rew[0]))
        assert (term, trunc) == (t == 19, False)
    venv = make_vec_env(cfg, 4, seed=1)
    o = venv.reset()
    assert o.shape == (4, 8) and o.dtype == np.float32
    for _ in range(20):
        o2, r, d, infos = venv.step(np.zeros((4, 3), dtype=np.float32))
    assert d.all() and "terminal_observation" in infos[0]
    np.testing.assert_allclose(o2[:, 7], 0.0)  # reset: s_0 = 0
    assert infos[0]["terminal_observation"][7] == pytest.approx(1.0)
