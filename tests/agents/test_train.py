"""Training side: smoke runs, policy.pt, resume, determinism, config errors."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import ExplorationType, set_exploration_type

from cps_bench.agents import loop
from cps_bench.agents.common import Curves, progress_enabled
from cps_bench.agents.loop import CheckpointClock
from cps_bench.agents.ppo import PPO
from cps_bench.agents.training import TrainResult, load_policy, make_train_env, train
from cps_bench.config.schema import ConfigError, load
from cps_bench.controllers.assembly import make_env
from tests.on_demand import OnDemand

PAIRS = [("pid", "ppo"), ("pid", "ddpg"), ("mpc", "ppo"), ("mpc", "ddpg")]
TIMING_CURVES = {"train/frames_per_s"}  # wall-clock dependent


def smoke_cfg(controller: str, algo: str, *extra: str):
    return load([f"controller={controller}", f"algo={algo}", "debug=smoke", *extra])


# the fast suite trains two of the pairs; the other two run in make test-slow
CASES = [p if p in (("pid", "ppo"), ("mpc", "ddpg")) else pytest.param(*p, marks=pytest.mark.slow)
         for p in PAIRS]  # fmt: skip


@pytest.fixture(scope="module")
def smoke_runs(tmp_path_factory) -> dict[tuple[str, str], TrainResult]:
    """The smoke trainings, shared by the tests of this module (each trained once)."""

    def make(pair: tuple[str, str]) -> TrainResult:
        torch.set_num_threads(1)
        return train(smoke_cfg(*pair), job_dir=tmp_path_factory.mktemp("_".join(pair)))

    return OnDemand(make)


def _params(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _curves(res: TrainResult) -> dict:
    return {k: v for k, v in res.curves.items() if k not in TIMING_CURVES}


@pytest.mark.parametrize(("ctrl", "algo"), CASES)
def test_smoke_policy_in_bounds_and_saved(smoke_runs, ctrl, algo):
    res = smoke_runs[ctrl, algo]
    cfg = smoke_cfg(ctrl, algo)
    assert res.frames == cfg.train.total_frames == 4800
    assert res.train_time_s > 0 and res.cpu_pct >= 0
    env = make_env(cfg, 5, seed=123)
    td = env.reset()
    spec = env.action_spec
    with torch.no_grad():
        action = res.policy(td.clone())["action"]
    assert action.shape == spec.shape
    assert spec.is_in(action)
    # policy.pt: plain tensors, weights_only, same outputs, norm state included
    blob = torch.load(res.policy_path, weights_only=True)
    assert blob["algo"] == algo and blob["controller"] == ctrl
    policy, norm_state = load_policy(res.policy_path, cfg)
    with torch.no_grad():
        torch.testing.assert_close(policy(td.clone())["action"], action)
    assert set(norm_state) == set(res.norm_state) and norm_state["count"] > 0
    for k, v in res.norm_state.items():
        torch.testing.assert_close(norm_state[k], v)
    # the policy is not the zero action everywhere (it is a trained network)
    assert action.abs().max() > 0


@pytest.mark.parametrize(("ctrl", "algo"), CASES)
def test_smoke_curves(smoke_runs, ctrl, algo):
    curves = smoke_runs[ctrl, algo].curves
    loss = "train/loss_objective" if algo == "ppo" else "train/loss_value"
    for name in (
        "train/episode_return",
        "train/mse",
        "train/abs_e",
        "train/mse_meas",
        "train/abs_e_meas",
        "train/frames_per_s",
        loss,
    ):
        assert curves.get(name), name
    frames = [f for f, _ in curves["train/mse"]]
    assert frames == sorted(frames) and frames[-1] == 4800
    assert all(v >= 0 for _, v in curves["train/mse"])


def test_load_policy_rejects_other_algo(smoke_runs):
    with pytest.raises(ValueError, match="algo"):
        load_policy(smoke_runs["pid", "ppo"].policy_path, smoke_cfg("pid", "ddpg"))


# slow: a resumed run bit-identical to the uninterrupted one (test_resume.py, fast) already
# needs a training run to repeat itself exactly
@pytest.mark.slow
@pytest.mark.parametrize("algo", ["ppo", "ddpg"])
def test_determinism(smoke_runs, tmp_path, algo):
    again = train(smoke_cfg("pid", algo), job_dir=tmp_path / "a")
    ref = smoke_runs["pid", algo]
    p_ref, p_new = _params(ref.policy), _params(again.policy)
    assert p_ref.keys() == p_new.keys()
    for k in p_ref:
        torch.testing.assert_close(p_new[k], p_ref[k], rtol=0, atol=0)
    assert _curves(again) == _curves(ref)
    other = train(smoke_cfg("pid", algo, "seed=1"), job_dir=tmp_path / "b")
    assert any(not torch.equal(v, _params(other.policy)[k]) for k, v in p_ref.items())


@pytest.mark.parametrize("algo", ["ppo", pytest.param("ddpg", marks=pytest.mark.slow)])
def test_resume_reaches_full_budget(tmp_path, algo):
    half = train(smoke_cfg("pid", algo, "train.total_frames=2400"), job_dir=tmp_path)
    assert half.frames == 2400
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    assert ckpt["seeds"] == [0] and len(ckpt["loops"]) == 1  # a set of one
    assert ckpt["loops"][0]["frames"] == 2400 and ckpt["loops"][0]["iteration"] >= 1
    assert not list(tmp_path.glob("*.tmp"))
    full = train(smoke_cfg("pid", algo, "train.resume=true"), job_dir=tmp_path)
    assert full.frames == 4800
    frames = [f for f, _ in full.curves["train/mse"]]
    assert frames == sorted(frames) and frames[-1] == 4800
    assert frames[0] <= 2400  # the curves of the first part are kept
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=True)["loops"][0]["frames"] == 4800
    if algo == "ddpg":
        assert "buffer" in ckpt["algo_state"]


def test_resume_without_checkpoint_starts_fresh(tmp_path):
    res = train(
        smoke_cfg("pid", "ppo", "train.resume=true", "train.total_frames=1200"), job_dir=tmp_path
    )
    assert res.frames == 1200


def test_ppo_deterministic_policy_is_the_actor_mode():
    """policy.pt's actor is the collection policy's action under DETERMINISTIC (its mode)."""
    cfg = smoke_cfg("pid", "ppo")
    env = make_train_env(cfg)
    learner = PPO(cfg, env, [cfg.seed])
    with torch.no_grad():
        torch.nn.init.normal_(learner.actor[-2], std=1.0)  # move off the near-zero init
    det = learner.seed_policy(0)
    td = env.reset()
    td["observation"] = torch.randn_like(td["observation"]) * 3
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        a_actor = learner.policy(td.clone())["action"]
    with torch.no_grad():
        a_det = det(td.clone())["action"]
    torch.testing.assert_close(a_det, a_actor)
    assert a_det.abs().max() > 0.01


class FakeTracker:
    def __init__(self):
        self.calls: list[dict] = []

    def log_metric_series(self, series):
        self.calls.append({k: list(v) for k, v in series.items()})


def test_curves_flush_each_point_once():
    tracker = FakeTracker()
    c = Curves(tracker)
    c.add(10, {"a": 1.0, "b": float("nan")})
    c.flush()
    c.add(20, {"a": 2.0})
    c.flush()
    c.flush()
    assert tracker.calls == [{"train/a": [(10, 1.0)]}, {"train/a": [(20, 2.0)]}]


def test_train_logs_curves_to_tracker(tmp_path):
    tracker = FakeTracker()
    res = train(
        smoke_cfg("pid", "ppo", "train.total_frames=2400"), job_dir=tmp_path, tracker=tracker
    )
    logged: dict[str, list] = {}
    for call in tracker.calls:
        for k, v in call.items():
            logged.setdefault(k, []).extend(v)
    assert logged == res.curves


def test_progress_quiet(monkeypatch):
    cfg = smoke_cfg("pid", "ppo", "train.progress=true")
    monkeypatch.setattr("sys.stdout.isatty", lambda: False, raising=False)
    assert not progress_enabled(cfg)
    monkeypatch.setattr("sys.stdout.isatty", lambda: True, raising=False)
    assert progress_enabled(cfg)
    assert not progress_enabled(smoke_cfg("pid", "ppo", "train.progress=false"))


@pytest.mark.parametrize(
    ("overrides", "key"),
    [
        (["algo=ppo", "train.total_frames=0"], "train.total_frames"),
        (["algo=ddpg", "train.total_frames=-5"], "train.total_frames"),
        (["algo=ppo", "algo.minibatch_size=1000"], "algo.minibatch_size"),
        (["algo=ppo", "debug=smoke", "algo.minibatch_size=7"], "algo.minibatch_size"),
        (["algo=ppo", "train.num_envs=7"], "algo.frames_per_batch"),
        (["algo=ddpg", "algo.frames_per_batch=100", "train.num_envs=16"], "algo.frames_per_batch"),
        (["algo=ppo", "algo.gamma=1.5"], "algo.gamma"),
        (["algo=ddpg", "algo.noise=pink"], "algo.noise"),
        (["algo=ddpg", "algo.batch_size=0"], "algo.batch_size"),
        (["train.checkpoint_interval_s=-1"], "train.checkpoint_interval_s"),
    ],
)
def test_config_errors_name_the_key(overrides, key):
    with pytest.raises(ConfigError) as err:
        load(overrides)
    assert err.value.key == key
    assert key in str(err.value)


def test_algo_none_ignores_the_budget():
    assert load(["train.total_frames=0"]).algo.name == "none"


def test_checkpoint_clock(monkeypatch):
    now = [100.0]
    monkeypatch.setattr(loop.time, "perf_counter", lambda: now[0])
    every = CheckpointClock(every=2, interval_s=0)
    assert [i for i in range(1, 9) if every.due(i)] == [2, 4, 6, 8]
    clock = CheckpointClock(every=2, interval_s=60)
    got = []
    for i in range(1, 13):  # 25 s an iteration
        now[0] += 25.0
        if clock.due(i):
            got.append(i)
    # 50 s after the start: too early; 100 s: due (a multiple of 2); then 60 s after 100 s
    assert got == [4, 8, 12]


@pytest.mark.slow  # the clock test above holds the rule
def test_checkpoints_written_by_the_clock(tmp_path, monkeypatch):
    """Smoke budget: 24 iterations of 200 frames, a checkpoint every 6th (interval 0) and at
    the end, or only at the end (an interval longer than the run); the two runs end the
    same: policy, curves (timing curves aside) and final checkpoint."""
    saved = []
    real = loop.atomic_save

    def save(obj, path, **kw):
        saved.append(obj["loops"][0]["iteration"])
        real(obj, path, **kw)

    monkeypatch.setattr(loop, "atomic_save", save)
    runs = {}
    for interval in (0, 3600):
        saved.clear()
        cfg = smoke_cfg(
            "pid", "ddpg", "train.checkpoint_every=6", f"train.checkpoint_interval_s={interval}"
        )
        runs[interval] = train(cfg, job_dir=tmp_path / str(interval))
        assert saved == ([6, 12, 18, 24, 24] if interval == 0 else [24])
    a, b = runs[0], runs[3600]
    assert a.frames == b.frames == 4800
    pa, pb = _params(a.policy), _params(b.policy)
    assert pa.keys() == pb.keys() and all(torch.equal(pa[k], pb[k]) for k in pa)
    assert _curves(a) == _curves(b)
