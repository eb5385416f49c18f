"""Pieces shared by the PPO and DDPG trainers: networks, curves, progress, checkpoint files.

The training loop itself is :mod:`cps_bench.agents.loop`.
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP

from cps_bench.config.base import ConfigError
from cps_bench.records import atomic

if TYPE_CHECKING:
    from cps_bench.config.schema import Config

ACTIVATIONS: dict[str, type[nn.Module]] = {"tanh": nn.Tanh, "relu": nn.ReLU}


@dataclass
class TrainResult:
    """What :func:`cps_bench.agents.train` hands to the entry point.

    Args:
        policy: deterministic actor, a ``TensorDictModule`` reading ``"observation"`` and
            writing ``"action"`` (no exploration context needed).
        norm_state: state dict of the controller wrapper's ``RunningNorm`` after training.
        frames: frames collected (over all parallel episodes).
        train_time_s: wall time of the training loop, over every segment of a resumed run
            (the time of the segments before a kill, up to the checkpoint resumed from, is
            carried in the checkpoint).
        cpu_pct: mean process CPU % over the training phase (100 % = all cores).
        curves: ``"train/<name>" -> [(frames, value)]``.
        policy_path: where ``policy.pt`` was written.
        train_cpu_s: CPU seconds of the training loop, over every segment of a resumed run
            (a set's divided by the number of its seeds).
        batched_policy: the deterministic policy of every seed of the run at once (the same
            module on each result of a set): reads a group-major ``"observation"``
            ``[S*E, d]`` (group ``k`` = seed ``k``), writes ``"action"``.
        resumed_from: the frame a resumed run continued from (None: not resumed).
        prior_cpu_s: CPU seconds of the segments before the checkpoint resumed from (a
            caller measuring the CPU seconds itself adds them; a set's divided by its seeds).
    """

    policy: nn.Module
    norm_state: dict
    frames: int
    train_time_s: float
    cpu_pct: float
    curves: dict[str, list[tuple[int, float]]]
    policy_path: Path
    train_cpu_s: float | None = None
    batched_policy: nn.Module | None = None
    resumed_from: int | None = None
    prior_cpu_s: float = 0.0


# --------------------------------------------------------------------------- data


def end_at_time_limit(data: TensorDictBase) -> TensorDictBase:
    """Mark the last step of every episode terminal: value targets do not bootstrap past it.

    Episodes last exactly ``episode.steps`` steps and the observation carries ``s_k = k/N``,
    so the time limit is part of the task (the return is a finite-horizon sum). The env
    reports it as ``truncated``; bootstrapping there would use the value of ``s = 1``, a
    state no transition starts from (pure extrapolation, which a Q critic can inflate up to
    ``R_T / (1 - gamma)``). Sets ``("next", "terminated")`` to ``("next", "done")``.
    """
    data.set(("next", "terminated"), data.get(("next", "done")).clone())
    return data


# --------------------------------------------------------------------------- networks


def make_mlp(in_dim: int, out_dim: int, hidden: list[int], activation: str) -> MLP:
    """An MLP with ``hidden`` widths and ``activation`` (``tanh`` | ``relu``)."""
    return MLP(
        in_features=in_dim,
        out_features=out_dim,
        num_cells=list(hidden),
        activation_class=ACTIVATIONS[activation],
    )


class BoxMap(nn.Module):
    """``center + half_range * x``: a point of ``[-1, 1]^d`` on the box ``[low, high]``.

    Args:
        low, high: the box ([act_dim]).
    """

    def __init__(self, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.register_buffer("center", ((high + low) / 2).detach().clone())
        self.register_buffer("half_range", ((high - low) / 2).detach().clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.center + self.half_range * x


class BoundedMLP(BoxMap):
    """``center + half_range * tanh(mlp(obs))``: an MLP squashed onto a box.

    This is the deterministic policy of both algorithms: for PPO it is the deterministic
    sample of the ``TanhNormal`` (the tanh of the Gaussian's mean, mapped on the action
    bounds); for DDPG it is the actor itself.

    Args:
        mlp: maps the observation to the pre-tanh action.
        low, high: action bounds ([act_dim]).
    """

    def __init__(self, mlp: nn.Module, low: torch.Tensor, high: torch.Tensor):
        super().__init__(low, high)
        self.mlp = mlp

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return super().forward(torch.tanh(self.mlp(obs)))


def deterministic_policy(mlp: nn.Module, low: torch.Tensor, high: torch.Tensor) -> TensorDictModule:
    """``TensorDictModule(BoundedMLP)`` reading ``"observation"``, writing ``"action"``."""
    return TensorDictModule(
        BoundedMLP(mlp, low, high), in_keys=["observation"], out_keys=["action"]
    )


POLICY_FORMAT = 1  # bumped when policy.pt changes in a way load_policy cannot read


def save_policy(
    path: Path,
    policy: TensorDictModule,
    *,
    cfg: Config,
    norm_state: dict,
    hidden: list[int],
    activation: str,
) -> None:
    """Write ``policy.pt``: plain tensors and containers, loadable with ``weights_only=True``."""
    net: BoundedMLP = policy.module
    blob = {
        "format": POLICY_FORMAT,
        "algo": cfg.algo.name,
        "controller": cfg.controller.name,
        "obs_dim": int(net.mlp.in_features),
        "act_dim": int(net.center.numel()),
        "hidden": [int(h) for h in hidden],
        "activation": activation,
        "low": (net.center - net.half_range).detach().clone(),
        "high": (net.center + net.half_range).detach().clone(),
        "actor": {k: v.detach().clone() for k, v in net.state_dict().items()},
        "norm": {k: v.detach().clone() for k, v in norm_state.items()},
    }
    atomic_save(blob, path)


def load_policy(path: Path, cfg: Config | None = None) -> tuple[TensorDictModule, dict]:
    """Rebuild the deterministic actor saved by :func:`save_policy`.

    Args:
        path: ``policy.pt``.
        cfg: if given, the stored algorithm and controller must match it.

    Returns:
        ``(policy, norm_state)``: the actor in eval mode, and the ``RunningNorm`` state to
        load into the evaluation env's controller wrapper (then freeze it).
    """
    try:
        blob = load_tensors(Path(path))
    except UnreadableFile as exc:
        raise ValueError(f"{exc}; retrain the job or copy its policy.pt again") from None
    if not isinstance(blob, dict) or blob.get("format") != POLICY_FORMAT:
        found = blob.get("format") if isinstance(blob, dict) else type(blob).__name__
        raise ValueError(
            f"{path} is not a policy of format {POLICY_FORMAT} (found format {found!r}); "
            "retrain with this version"
        )
    if cfg is not None:
        for key, want in (("algo", cfg.algo.name), ("controller", cfg.controller.name)):
            if blob[key] != want:
                raise ValueError(
                    f"{path} holds a {key}={blob[key]!r} policy, the config asks {want!r}"
                )
    mlp = make_mlp(blob["obs_dim"], blob["act_dim"], blob["hidden"], blob["activation"])
    policy = deterministic_policy(mlp, blob["low"], blob["high"])
    policy.module.load_state_dict(blob["actor"])
    policy.eval()
    return policy, blob["norm"]


# --------------------------------------------------------------------------- curves


class EpisodeStats:
    """Accumulates training-episode statistics from collected batches.

    Per step: the measured error ``("ref","r") - "y_meas"`` and the true error
    ``("ref","r") - ("plant","y")``; per finished episode: the return (``RewardSum``).
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.n_steps = 0
        self.sums = defaultdict(float)
        self.returns: list[torch.Tensor] = []
        self.losses: dict[str, list[torch.Tensor]] = defaultdict(list)

    def add_batch(self, data: TensorDictBase) -> None:
        r = data.get(("ref", "r"))
        e_meas = r - data.get("y_meas")
        e_true = r - data.get(("plant", "y"))
        self.n_steps += r.numel()
        self.sums["abs_e_meas"] += e_meas.abs().sum().item()
        self.sums["mse_meas"] += e_meas.square().sum().item()
        self.sums["abs_e"] += e_true.abs().sum().item()
        self.sums["mse"] += e_true.square().sum().item()
        done = data.get(("next", "done")).squeeze(-1)
        if done.any():
            self.returns.append(data.get(("next", "episode_reward")).squeeze(-1)[done])

    def state_dict(self) -> dict:
        """What has accumulated since the last :meth:`pop` (a checkpoint between two points)."""
        return {
            "n_steps": self.n_steps,
            "sums": dict(self.sums),
            "returns": [r.clone() for r in self.returns],
            "losses": {k: [v.clone() for v in vs] for k, vs in self.losses.items()},
        }

    def load_state_dict(self, state: dict) -> None:
        self.reset()
        self.n_steps = int(state["n_steps"])
        self.sums.update(state["sums"])
        self.returns = list(state["returns"])
        for k, vs in state["losses"].items():
            self.losses[k] = list(vs)

    def add_losses(self, losses: dict[str, torch.Tensor]) -> None:
        for k, v in losses.items():
            self.losses[k].append(v.detach().reshape(-1))

    @property
    def episodes(self) -> int:
        return sum(int(x.numel()) for x in self.returns)

    def pop(self) -> dict[str, float]:
        """Means since the last :meth:`pop` (keys without the ``train/`` prefix); resets."""
        out: dict[str, float] = {}
        if self.n_steps:
            out.update({k: v / self.n_steps for k, v in self.sums.items()})
        if self.returns:
            out["episode_return"] = torch.cat(self.returns).mean().item()
        for k, v in self.losses.items():
            out[k] = torch.cat(v).float().mean().item()
        self.reset()
        return out


class Curves:
    """``"train/<name>" -> [(frames, value)]``, pushed to a tracker in batches.

    Args:
        tracker: a :class:`cps_bench.records.tracking.Tracker` or None.
        curves: points to start from (a resumed run).
    """

    def __init__(self, tracker=None, curves: dict[str, list] | None = None):
        self.tracker = tracker
        self.curves: dict[str, list[tuple[int, float]]] = defaultdict(list)
        for k, v in (curves or {}).items():
            self.curves[k] = [(int(s), float(x)) for s, x in v]
        self._sent = {k: len(v) for k, v in self.curves.items()}

    def add(self, frames: int, metrics: dict[str, float]) -> None:
        for k, v in metrics.items():
            if v is not None and math.isfinite(v):
                self.curves[f"train/{k}"].append((int(frames), float(v)))

    def last(self, name: str) -> float | None:
        pts = self.curves.get(f"train/{name}")
        return pts[-1][1] if pts else None

    def flush(self) -> None:
        """Log the points not logged yet through ``tracker.log_metric_series``."""
        if self.tracker is None:
            return
        new = {k: v[self._sent.get(k, 0) :] for k, v in self.curves.items()}
        new = {k: v for k, v in new.items() if v}
        if new:
            self.tracker.log_metric_series(new)
        self._sent = {k: len(v) for k, v in self.curves.items()}

    def as_dict(self) -> dict[str, list[tuple[int, float]]]:
        return {k: list(v) for k, v in self.curves.items()}


# --------------------------------------------------------------------------- progress


def progress_enabled(cfg: Config) -> bool:
    """The bar shows on a terminal (stdout a TTY) unless ``train.progress=false``."""
    return bool(cfg.train.progress) and sys.stdout.isatty()


class Progress:
    """tqdm bar over collected frames with frames/s, ETA and the last mean return."""

    def __init__(self, cfg: Config, *, initial: int, desc: str):
        self.bar = None
        if progress_enabled(cfg):
            from tqdm import tqdm

            self.bar = tqdm(
                total=cfg.train.total_frames,
                initial=initial,
                unit="frames",
                unit_scale=True,
                desc=desc,
                file=sys.stdout,
                dynamic_ncols=True,
            )

    def update(self, frames: int, ret: float | None) -> None:
        if self.bar is None:
            return
        if ret is not None:
            self.bar.set_postfix(ret=f"{ret:.2f}", refresh=False)
        self.bar.update(frames)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


class Rate:
    """Frames per second between two calls of :meth:`tick`."""

    def __init__(self) -> None:
        self.t = time.perf_counter()
        self.frames = 0

    def add(self, frames: int) -> None:
        self.frames += frames

    def tick(self) -> float:
        now = time.perf_counter()
        fps = self.frames / max(now - self.t, 1e-9)
        self.t, self.frames = now, 0
        return fps


# --------------------------------------------------------------------------- checkpoints


def previous_checkpoint(path: Path) -> Path:
    """Where the checkpoint before ``path`` is kept (``checkpoint.prev.pt``)."""
    path = Path(path)
    return path.with_name(f"{path.stem}.prev{path.suffix}")


def atomic_save(obj: Any, path: Path, *, keep_previous: bool = False) -> None:
    """``torch.save`` to a temporary file next to ``path``, then ``os.replace``.

    With ``keep_previous`` the file being replaced is kept as :func:`previous_checkpoint`,
    so a latest checkpoint that turns out unreadable still has one to fall back on.
    """
    path = Path(path)
    # torch names the zip's folder after the file: "<name>.tmp" keeps it "<name>/" (the bytes)
    with atomic.replacing(path, path.with_name(path.name + ".tmp")) as tmp:
        try:
            torch.save(obj, tmp)
        except RuntimeError as exc:  # torch's writer does not say why a write failed
            full = atomic.full_disk_error(path)
            if full is None:
                raise
            raise full from exc
        if keep_previous and path.exists():
            os.replace(path, previous_checkpoint(path))


class UnreadableFile(ValueError):
    """A ``policy.pt`` or ``checkpoint.pt`` torch cannot read; the message names the file."""

    def __init__(self, path: Path, reason: str):
        self.path, self.reason = Path(path), reason
        super().__init__(f"{path} cannot be read ({reason})")


def _unreadable_reason(exc: BaseException) -> str:
    """Why torch could not read a file, in our words: torch's own message of a file of
    other objects than tensors advises ``weights_only=False``, which would run the file's
    code (unsafe) and is never what a damaged file needs."""
    import pickle

    text = str(exc)
    if isinstance(exc, PermissionError):
        return "permission denied"
    if isinstance(exc, pickle.UnpicklingError) or "weights_only" in text:
        return "damaged, or not a file of tensors written by cps_bench"
    if isinstance(exc, EOFError) or not text.strip():
        return "empty or cut short"
    if "zip archive" in text or "central directory" in text or isinstance(exc, OSError):
        return "cut short or damaged: not a complete torch file"
    return f"{type(exc).__name__}: {text.splitlines()[0][:100]}"


def load_tensors(path: Path) -> Any:
    """``torch.load(path, weights_only=True)``; an unreadable file raises
    :class:`UnreadableFile` (torch's warnings and advice left out)."""
    import warnings

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return torch.load(Path(path), weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:  # truncated or corrupt: torch raises several kinds
        raise UnreadableFile(path, _unreadable_reason(exc)) from exc


class CheckpointError(ConfigError):
    """``train.resume=true`` found no readable checkpoint; the message names the file."""

    def __init__(self, path: Path, reason: str):
        super().__init__("train.resume", True, f"{path} cannot be read ({reason})")


def _read_checkpoint(path: Path) -> dict:
    try:
        return load_tensors(path)
    except UnreadableFile as exc:
        raise CheckpointError(path, exc.reason) from exc


def load_checkpoint(path: Path, cfg: Config, *, warn: bool = True) -> dict | None:
    """The checkpoint of ``path`` if ``train.resume`` is set and it exists, else None.

    A latest checkpoint that cannot be read falls back, with a warning (unless not
    ``warn``), to the one kept before it; when there is none (or it is unreadable too) a
    :class:`CheckpointError` names the file.
    """
    path = Path(path)
    prev = previous_checkpoint(path)
    if not cfg.train.resume or not (path.exists() or prev.exists()):
        return None
    try:
        ckpt = _read_checkpoint(path) if path.exists() else _read_checkpoint(prev)
    except CheckpointError as exc:
        if not path.exists() or not prev.exists():
            raise
        if warn:
            print(f"warning: {exc}; resuming from {prev}", file=sys.stderr, flush=True)
        ckpt = _read_checkpoint(prev)
    if ckpt.get("algo") != cfg.algo.name:
        raise ValueError(f"{path} is a {ckpt.get('algo')!r} checkpoint, not {cfg.algo.name!r}")
    return ckpt
