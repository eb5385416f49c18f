"""The agents' file and terminal outputs: what ``policy.pt`` holds, and a training bar that
follows the terminal's width."""

from __future__ import annotations

import io
import os
import sys
from types import SimpleNamespace

import pytest
import torch

from cps_bench.agents.common import (
    Progress,
    deterministic_policy,
    load_policy,
    make_mlp,
    save_policy,
)


def test_policy_file_is_plain_and_self_describing(tmp_path):
    """``policy.pt`` loads with ``weights_only=True`` and says what it holds: format 1, the
    algorithm and controller, the sizes, the action box and the normaliser's state."""
    torch.manual_seed(0)
    low, high = torch.tensor([-0.5, -2.0]), torch.tensor([1.5, 2.0])
    policy = deterministic_policy(make_mlp(3, 2, [8], "tanh"), low, high)
    norm = {"loc": torch.tensor([0.1, 0.2, 0.3]), "count": torch.tensor(7.0)}
    cfg = SimpleNamespace(algo=SimpleNamespace(name="ddpg"), controller=SimpleNamespace(name="pid"))
    path = tmp_path / "policy.pt"
    save_policy(path, policy, cfg=cfg, norm_state=norm, hidden=[8], activation="tanh")

    blob = torch.load(path, weights_only=True)
    assert set(blob) == {
        "format",
        "algo",
        "controller",
        "obs_dim",
        "act_dim",
        "hidden",
        "activation",
        "low",
        "high",
        "actor",
        "norm",
    }
    assert blob["format"] == 1
    assert (blob["algo"], blob["controller"]) == ("ddpg", "pid")
    assert (blob["obs_dim"], blob["act_dim"], blob["hidden"]) == (3, 2, [8])
    assert torch.equal(blob["low"], low) and torch.equal(blob["high"], high)
    assert torch.equal(blob["norm"]["loc"], norm["loc"]) and blob["norm"]["count"] == 7.0

    loaded, norm_state = load_policy(path, cfg)
    obs = torch.randn(5, 3)
    assert torch.equal(loaded.module(obs), policy.module(obs))
    assert torch.equal(norm_state["loc"], norm["loc"])

    # a policy.pt of another format is refused with a line naming the file and the format
    torch.save({**blob, "format": 2}, path)
    with pytest.raises(
        ValueError, match=r"policy.pt is not a policy of format 1 \(found format 2\)"
    ):
        load_policy(path, cfg)


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True

    def fileno(self) -> int:  # the terminal's size is read on it (os.get_terminal_size)
        return 1


def test_progress_bar_follows_a_resized_terminal(monkeypatch):
    """Narrowing the terminal mid-run narrows the bar: the last line fits the new width."""
    width = {"cols": 120}
    monkeypatch.setattr(os, "get_terminal_size", lambda *a: os.terminal_size((width["cols"], 24)))
    term = _Terminal()
    monkeypatch.setattr(sys, "stdout", term)
    cfg = SimpleNamespace(train=SimpleNamespace(progress=True, total_frames=10_000))

    bar = Progress(cfg, initial=0, desc="ppo/pid")
    bar.update(2_000, -1.25)
    bar.close()
    wide = term.getvalue().replace("\n", "\r").split("\r")
    wide = max(len(line) for line in wide)
    assert 100 < wide < 120  # the bar spreads over the 120-column terminal (tqdm keeps one free)

    term.seek(0)
    term.truncate()
    bar = Progress(cfg, initial=0, desc="ppo/pid")
    bar.update(2_000, -1.25)
    width["cols"] = 90  # the user narrows the window
    bar.update(2_000, -1.0)
    bar.close()
    lines = term.getvalue().replace("\n", "\r").split("\r")
    lines = [line.rstrip() for line in lines if line.strip()]  # spaces erase a longer line
    assert "4.00k/10.0k" in lines[-1]
    bars = [line.split("|")[1] for line in lines if line.count("|") == 2]
    assert 70 < len(lines[-1]) < 90  # the bar itself shrinks: the text stays whole
    assert len(bars[-1]) < len(bars[0]) - 20
