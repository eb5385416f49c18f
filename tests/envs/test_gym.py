"""Tests of the gymnasium adapter and its registered ids."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import cps_bench.envs.gym  # noqa: F401  (registers the ids)
from cps_bench.config.scenarios import training_config
from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.gym import CPSGymEnv

IDS = ["cps_bench/RLPID-v0", "cps_bench/RLMPC-v0"]


@pytest.mark.parametrize("env_id", [IDS[0], pytest.param(IDS[1], marks=pytest.mark.slow)])
def test_check_env(env_id: str) -> None:
    env = gymnasium.make(env_id, disable_env_checker=True)
    check_env(env.unwrapped)
    pid = env_id.endswith("RLPID-v0")
    dim = env.unwrapped.env.observation_spec["observation"].shape[-1]
    # the default residual action: the three PID gains, or the MPC's one ratio w_du / w_y
    assert env.action_space.shape == ((3,) if pid else (1,))
    assert env.observation_space.shape == (dim,)
    assert env.observation_space.dtype == np.float32
    n = 3 if pid else 2
    paper = gymnasium.make(
        env_id,
        overrides=["controller.obs=paper", "controller.action_mode=increment"],
        disable_env_checker=True,
    )
    assert paper.action_space.shape == (n,)
    check_env(paper.unwrapped)
    assert paper.observation_space.shape == (4 + n,)  # [z, parameters]: no clock by default
    assert np.isfinite(paper.observation_space.high).all()
    clock = gymnasium.make(
        env_id,
        overrides=["controller.obs=paper", "controller.obs_clock=true"],
        disable_env_checker=True,
    )
    check_env(clock.unwrapped)
    assert clock.observation_space.shape == (4 + n + 1,)  # [z, parameters, s_k]


def test_spaces_follow_config() -> None:
    env = CPSGymEnv(load(["controller=pid", "controller.action_mode=increment"]))
    np.testing.assert_allclose(env.action_space.high, [0.1, 0.1, 0.02], rtol=1e-6)
    np.testing.assert_allclose(env.action_space.low, [-0.1, -0.1, -0.02], rtol=1e-6)
    env = gymnasium.make(
        "cps_bench/RLMPC-v0",
        overrides=["controller.action_mode=increment", "controller.action_scale=[0.5,0.05]"],
    )
    np.testing.assert_allclose(env.action_space.high, [0.5, 0.05], rtol=1e-6)
    env = CPSGymEnv(load(["controller=pid"]))  # the default residual action lives in [-1, 1]
    np.testing.assert_allclose(env.action_space.high, np.ones(3), rtol=1e-6)


@pytest.mark.parametrize("clock", [False, True])
@pytest.mark.parametrize("interface", ["v1", "v0"])
def test_episode_ends_after_300_steps(interface: str, clock: bool) -> None:
    """v1 with the clock observed: the horizon terminates the episode; without it (the
    default) and with v0: the episode is truncated."""
    over = ["controller.obs_clock=true"] if clock else []
    env = gymnasium.make(
        "cps_bench/RLPID-v0", disable_env_checker=True, interface=interface, overrides=over
    ).unwrapped
    ends = "terminated" if interface == "v1" and clock else "truncated"
    env.action_space.seed(0)
    obs, info = env.reset(seed=0)
    assert set(info) == {"r", "y", "y_meas", "u", "attack"}
    for k in range(1, 301):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert obs in env.observation_space and isinstance(reward, float)
        assert terminated is (k == 300 and ends == "terminated"), k
        assert truncated is (k == 300 and ends == "truncated"), k
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.action_space.sample())
    env.reset()
    assert env.step(env.action_space.sample())[3] is False


def test_overrides_reach_the_config() -> None:
    env = gymnasium.make("cps_bench/RLPID-v0", overrides=["episode.steps=40"]).unwrapped
    assert env.cfg.episode.steps == 40
    env.reset(seed=1)
    steps = 1
    while not any(env.step(np.zeros(3, np.float32))[2:4]):
        steps += 1
    assert steps == 40


def _first_obs(env: CPSGymEnv, seed: int, n: int = 20) -> np.ndarray:
    rng = np.random.default_rng(0)
    rows = [env.reset(seed=seed)[0]]
    for _ in range(n):
        a = rng.uniform(env.action_space.low, env.action_space.high).astype(np.float32)
        rows.append(env.step(a)[0])
    return np.stack(rows)


def test_same_seed_same_first_observations() -> None:
    cfg = load(["controller=pid"])
    a, b = CPSGymEnv(cfg), CPSGymEnv(cfg)
    obs_a = _first_obs(a, 7)
    np.testing.assert_array_equal(obs_a, _first_obs(b, 7))
    np.testing.assert_array_equal(obs_a, _first_obs(a, 7))  # re-seeding restarts the stream
    assert not np.array_equal(obs_a, _first_obs(a, 8))


def test_matches_torchrl_rollout() -> None:
    """The adapter's fast step path gives the same stream as the TorchRL env it wraps."""
    cfg = load(["controller=pid", "seed=3"])
    gym_env = CPSGymEnv(cfg, interface="v0")
    env = make_env(training_config(cfg), 1, attacks=cfg.train.attacks)
    env.set_seed(11)
    td = env.reset()
    obs, _ = gym_env.reset(seed=11)
    np.testing.assert_array_equal(obs, td["observation"][0].numpy())
    rng = np.random.default_rng(1)
    for _ in range(50):
        a = rng.uniform(-0.1, 0.1, 3).astype(np.float32)
        td["action"] = torch.from_numpy(a).reshape(1, 3)
        td = env.step(td)
        obs, reward, _, _, info = gym_env.step(a)
        nxt = td["next"]
        np.testing.assert_array_equal(obs, nxt["observation"][0].numpy())
        assert reward == nxt["reward"].item()
        assert info["y"] == nxt["plant", "y"].item() and info["u"] == nxt["controller", "u"].item()
        td = nxt


def test_v1_normaliser_is_fixed_and_shared_by_every_instance() -> None:
    from cps_bench.envs.gym import CALIB_EPISODES

    a = gymnasium.make("cps_bench/RLPID-v0", overrides=["seed=1"]).unwrapped
    b = gymnasium.make("cps_bench/RLPID-v0", overrides=["seed=2"]).unwrapped
    state = a.norm_state()
    assert float(state["count"]) == CALIB_EPISODES * 301  # 16 episodes: reset + 300 steps
    for key, value in b.norm_state().items():
        torch.testing.assert_close(value, state[key], rtol=0, atol=0)
    a.reset(seed=0)
    for _ in range(400):  # more than one episode, through an unseeded reset
        if any(a.step(a.action_space.sample())[2:4]):
            a.reset()
    torch.testing.assert_close(a.norm_state()["sum"], state["sum"], rtol=0, atol=0)
    # the agent's view of a state is the same whichever instance and history produced it
    np.testing.assert_array_equal(_first_obs(a, 5), _first_obs(b, 5))
    # the fitted features are centred on the calibration distribution: the first one, y_meas
    # (a level of 1-2), has mean 0 and unit variance over those episodes
    n = float(state["count"])
    mean = float(state["sum"][0]) / n
    var = float(state["sum_sq"][0]) / n - mean**2
    assert 1.0 < mean < 2.0 and 0.05 < var < 1.0


def test_v0_normaliser_adapts_per_instance() -> None:
    a = gymnasium.make("cps_bench/RLPID-v0", interface="v0").unwrapped
    a.reset(seed=0)
    first = a.norm_state()["count"].item()
    a.step(np.zeros(3, np.float32))
    assert a.norm_state()["count"].item() == first + 1


@pytest.mark.parametrize(
    "interface",
    [
        pytest.param("v1", marks=pytest.mark.slow),
        pytest.param("v0", marks=pytest.mark.slow),
    ],  # v0: the former adapter; test_gym_example scores an agent through the adapter
)
def test_torchrl_policy_scores_the_agent_as_it_was_trained(interface: str) -> None:
    """The zero action through the adapter's policy is the fixed controller, bit for bit."""
    from cps_bench.evaluation.evaluate import evaluate

    cfg = load(["controller=mpc", "eval.episodes=2", "eval.heldout=[]", "eval.timing_steps=5"])
    env = CPSGymEnv(cfg, interface=interface)
    seen = []

    def predict(obs):
        seen.append(obs.shape)
        return np.zeros((obs.shape[0], 1), np.float32)

    ev = evaluate(cfg, policy=env.torchrl_policy(predict), norm_state=env.norm_state())
    fixed = evaluate(cfg)
    assert [r["mse"] for r in ev.rows] == [r["mse"] for r in fixed.rows]
    assert seen[0] == (2, env.observation_space.shape[0])
