"""A run killed after a checkpoint and resumed ends bit-identical to the uninterrupted run.

The kill is simulated by the ``kill_after`` fixture: the checkpoint writer of the training
loop writes the n-th checkpoint, then raises (as if the process died right after it).
"""

from __future__ import annotations

import pytest
import torch

from cps_bench.agents import loop
from cps_bench.agents.common import CheckpointError, atomic_save
from cps_bench.agents.training import load_policy, train
from cps_bench.config.schema import load
from cps_bench.evaluation.evaluate import evaluate
from tests.on_demand import OnDemand
from tests.pins.make_pins import WALL_CLOCK
from tests.trees import tree_diff

TIMING = ("per_s", "time", "cpu")  # wall-clock curves
ALGOS = ("ppo", "ddpg")


class Killed(Exception):
    """The simulated kill."""


@pytest.fixture
def kill_after(monkeypatch):
    """``kill_after(n)``: the run dies right after writing its n-th checkpoint."""

    def arm(n: int) -> None:
        count = [0]

        def save(obj, path, **kwargs):
            atomic_save(obj, path, **kwargs)
            count[0] += 1
            if count[0] == n:
                raise Killed(f"killed after checkpoint {n}")

        monkeypatch.setattr(loop, "atomic_save", save)

    return arm


def _cfg(algo: str, *extra: str):
    return load(["controller=pid", f"algo={algo}", "debug=smoke", *extra])


EVAL = ("eval.scenarios=[none,dos]", "eval.heldout=[replay]")  # three scenarios suffice


@pytest.fixture(scope="module")
def full_runs(tmp_path_factory) -> dict:
    """The uninterrupted smoke runs, shared by the tests here (each trained once, on demand)."""

    def make(algo: str):
        torch.set_num_threads(1)
        return train(_cfg(algo), job_dir=tmp_path_factory.mktemp(f"full_{algo}"))

    return OnDemand(make)


def _kpis(algo: str, policy_path) -> dict:
    cfg = _cfg(algo, *EVAL)
    policy, norm = load_policy(policy_path, cfg)
    with torch.no_grad():
        ev = evaluate(cfg, policy=policy, norm_state=norm)
    # NaN (a KPI without a value, e.g. detection without a detector) as a string: equal to itself
    return {
        r["scenario"]: {k: str(v) if v != v else v for k, v in r.items() if k not in WALL_CLOCK}
        for r in ev.rows
    }


@pytest.mark.parametrize(
    ("algo", "kill_at"), [("ppo", 1), pytest.param("ddpg", 5, marks=pytest.mark.slow)]
)
def test_resumed_run_is_bit_identical(tmp_path, full_runs, kill_after, algo, kill_at):
    cfg = _cfg(algo)
    full = full_runs[algo]

    kill_after(kill_at)
    with pytest.raises(Killed):
        train(cfg, job_dir=tmp_path / "cut")
    ckpt = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)
    every = cfg.train.checkpoint_every
    (loop_state,) = ckpt["loops"]  # a set of one seed
    assert ckpt["seeds"] == [cfg.seed]
    assert loop_state["iteration"] == kill_at * every
    assert 0 < loop_state["frames"] < cfg.train.total_frames
    if algo == "ddpg":  # mid-episode, after the warm-up: buffer, noise and updates in use
        assert loop_state["frames"] % (cfg.episode.steps * cfg.train.num_envs) != 0
        assert ckpt["algo_state"]["updates"] > 0

    resumed = train(_cfg(algo, "train.resume=true"), job_dir=tmp_path / "cut")
    assert resumed.frames == full.frames == cfg.train.total_frames
    p_full, p_res = full.policy.state_dict(), resumed.policy.state_dict()
    assert p_full.keys() == p_res.keys()
    for k in p_full:
        assert torch.equal(p_full[k], p_res[k]), k
    for k in full.norm_state:
        assert torch.equal(full.norm_state[k], resumed.norm_state[k]), k
    blob_full = torch.load(full.policy_path, weights_only=True)
    blob_res = torch.load(resumed.policy_path, weights_only=True)
    assert tree_diff(blob_full, blob_res) == []
    curves = {k: v for k, v in full.curves.items() if not any(t in k for t in TIMING)}
    assert curves == {k: v for k, v in resumed.curves.items() if k in curves}
    assert len(curves["train/mse"]) >= 2
    # the final checkpoints agree too: algorithm, env, carried observation, RNGs, statistics
    end_full = torch.load(full.policy_path.with_name("checkpoint.pt"), weights_only=True)
    end_res = torch.load(tmp_path / "cut" / "checkpoint.pt", weights_only=True)
    if algo == "ddpg":  # the replay buffer: its filled part (the rest is allocated memory)
        buf_full, buf_res = (
            end_full["algo_state"].pop("buffer"),
            end_res["algo_state"].pop("buffer"),
        )
        n = buf_full["size"]
        assert n == buf_res["size"] == cfg.train.total_frames
        assert buf_full["cursor"] == buf_res["cursor"]
        filled = [{k: v[:, :n] for k, v in b["data"].items()} for b in (buf_full, buf_res)]
        assert tree_diff(*filled) == []
    for ckpt_end in (end_full, end_res):  # counters and statistics (the curves: above)
        ckpt_end["loops"] = [{k: v for k, v in st.items() if k != "curves"} for st in ckpt_end["loops"]]  # fmt: skip
    for part in ("algo_state", "env", "collector", "rng", "loops"):
        assert tree_diff(end_full[part], end_res[part], part) == [], part
    # and so do the evaluation KPIs of policy.pt
    assert _kpis(algo, full.policy_path) == _kpis(algo, resumed.policy_path)


@pytest.mark.slow  # the control of the bit-identity test above: it can fail
def test_resume_with_another_env_state_differs(tmp_path, full_runs, kill_after):
    """The restored env state matters: another moment's env state gives another policy."""
    cfg = _cfg("ppo")
    full = full_runs["ppo"]
    kill_after(1)
    with pytest.raises(Killed):
        train(cfg, job_dir=tmp_path / "cut")
    path = tmp_path / "cut" / "checkpoint.pt"
    ckpt = torch.load(path, weights_only=True)
    end = torch.load(full.policy_path.with_name("checkpoint.pt"), weights_only=True)
    ckpt["env"] = end["env"]  # the env state at the end of the run
    atomic_save(ckpt, path)
    resumed = train(_cfg("ppo", "train.resume=true"), job_dir=tmp_path / "cut")
    p_full, p_res = full.policy.state_dict(), resumed.policy.state_dict()
    assert any(not torch.equal(p_full[k], p_res[k]) for k in p_full)


def test_older_checkpoint_format_is_one_clear_error(tmp_path):
    job = tmp_path / "job"
    atomic_save({"algo": "ppo", "iteration": 2, "frames": 2400}, job / "checkpoint.pt")
    with pytest.raises(CheckpointError) as err:
        train(_cfg("ppo", "train.resume=true"), job_dir=job)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith("train.resume=True is not allowed: ")
    assert "checkpoint format 1, this version resumes format 3 only" in msg


def test_a_single_seed_checkpoint_of_the_learner_before_the_set_of_one_is_refused(tmp_path):
    """Format 2: a single seed's run kept the state of a learner of its own; that state does
    not load into the one learner (a set of one), so it is refused in one line."""
    job = tmp_path / "job"
    atomic_save({"format": 2, "algo": "ppo", "iteration": 2, "frames": 2400}, job / "checkpoint.pt")
    with pytest.raises(
        CheckpointError, match="checkpoint format 2, this version resumes format 3 only"
    ):
        train(_cfg("ppo", "train.resume=true"), job_dir=job)


def test_resumed_run_counts_the_time_before_the_kill(tmp_path, kill_after, capsys):
    """The checkpoint carries the training time and CPU seconds spent up to it: the resumed
    run's ``train_time_s`` adds them (``prior_cpu_s`` for the caller's CPU count), and it
    says the frame it continues from."""
    cfg = _cfg("ppo")
    kill_after(2)
    with pytest.raises(Killed):
        train(cfg, job_dir=tmp_path / "cut")
    path = tmp_path / "cut" / "checkpoint.pt"
    ckpt = torch.load(path, weights_only=True)
    spent = ckpt["spent"]
    assert spent["train_time_s"] > 0 and spent["train_cpu_s"] >= 0
    capsys.readouterr()
    resumed = train(_cfg("ppo", "train.resume=true"), job_dir=tmp_path / "cut")
    frames = ckpt["loops"][0]["frames"]
    assert capsys.readouterr().out.startswith(
        f"[cps_bench] resuming from {path} at frame {frames} of {cfg.train.total_frames}"
    )
    assert resumed.resumed_from == frames
    assert resumed.prior_cpu_s == spent["train_cpu_s"]
    assert resumed.train_time_s > spent["train_time_s"]
    end = torch.load(path, weights_only=True)["spent"]  # the final checkpoint: the whole run
    assert end["train_time_s"] == pytest.approx(resumed.train_time_s, abs=0.5)
