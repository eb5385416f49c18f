"""A digest of every tensor the environment gives, over a range of configurations: to show
that a change which should not alter results does not alter a single bit.

For each configuration, ``make_env``'s environment (6 episodes, 30-step episodes, fixed
seed) is stepped 75 times with actions from a fixed generator through
``step_and_maybe_reset``, with a partial reset of some episodes every 11 steps (as
``tests/envs/test_step_driver.py`` does), once with the env's own step and once with
TorchRL's (``TransformedEnv``'s step and ``_StepMDP`` over the same transforms,
:func:`torchrl_step`). The digest (SHA-256) covers the key, dtype, shape and bytes of every
entry of every output, in order, and the state dict at the end. Run it on two revisions and
compare::

    python experiments/rollout_digest.py --out /tmp/before.json      # on the old revision
    python experiments/rollout_digest.py --against /tmp/before.json  # on the new one

``--against`` prints the configurations whose digest moved and exits 1 if any did (a file
written before the env had one step driver names the two steps ``[shortcuts on]`` and
``[shortcuts off]``: they are read as ``[step]`` and ``[torchrl step]``).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import torch
from torchrl.envs import TransformedEnv

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.step import CPSEnv

B, STEPS = 6, 75
CASES = {
    "pid lossy training mix lya": ["channel=lossy", "reward=lya"],
    "pid paper task exp": [
        "channel=lossy",
        "reward=exp",
        "controller.obs=paper",
        "controller.action_mode=increment",
    ],
    "pid residual random magnitudes and timing pro": [
        "reward=pro",
        "controller.action_mode=residual",
        "train.magnitudes=random",
        "attack.timing=random",
    ],
    "pid log increments ideal lin square effort": [
        "channel=ideal",
        "reward=lin",
        "controller.action_mode=log_increment",
        "reward.du_penalty=square",
        "reward.cost=0.5",
    ],
    "lya without shaping": ["reward=lya", "reward.shaping_gamma=1.0", "channel=lossy"],
    "actuator attacks": ["attack.target=actuator", "channel=lossy"],
    "mpc": ["controller=mpc", "channel=lossy"],
    "mpc oracle": ["controller=mpc", "controller.oracle=true"],
    "adaptive": ["controller=adaptive"],
    "tank plant": ["plant=tank", "channel=lossy"],
    "second-order plant": ["plant=second_order"],
    "lpv sinusoid": ["plant.tau_schedule=sinusoid", "channel=lossy"],
    "raw observations": ["algo=ddpg", "algo.obs_norm=sample"],
    "koopman": ["controller=koopman", "controller.id_steps=200"],
    "detector": ["detector=cusum", "channel=lossy"],
}
# beyond the training mix: each attack type of the evaluation on its own
SINGLE = ["drift", "noise", "dos", "fdi"]


class TorchRLStep(CPSEnv):
    """TorchRL's own step over a ``CPSEnv``'s transforms: ``TransformedEnv``'s ``_step``,
    ``_StepMDP``, ``batch_size`` and ``device`` (the reference the env's step is checked
    against)."""

    _step = TransformedEnv._step
    _step_mdp = TransformedEnv._step_mdp
    batch_size = TransformedEnv.batch_size
    device = TransformedEnv.device


def torchrl_step(env: CPSEnv) -> CPSEnv:
    """``env``, now stepped by TorchRL's transform machinery (:class:`TorchRLStep`)."""
    env.__class__ = TorchRLStep
    return env


def _feed(h, td) -> None:
    """Every entry of ``td``, in order (:func:`_feed_tree` of each)."""
    for key in td.keys(True, True):
        _feed_tree(h, str(key), td.get(key))


def digest(env, *, seed: int = 7) -> str:
    """SHA-256 over every output of :data:`STEPS` steps of ``env`` and its final state dict."""
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    h = hashlib.sha256()
    td = env.reset()
    _feed(h, td)
    n = env.batch_size[0]
    for i in range(STEPS):
        td.set("action", env.action_spec.rand())
        if i % 11 == 5:
            out = env.step(td)
            _feed(h, out)
            mask = torch.rand(n, 1, generator=gen) < 0.5
            td = env.reset(out["next"].clone().set("_reset", mask))
            _feed(h, td)
            continue
        out, td = env.step_and_maybe_reset(td)
        _feed(h, out)
        _feed(h, td)
    _feed_tree(h, "state", env.state_dict())
    return h.hexdigest()


def _feed_tree(h, key: str, value) -> None:
    """Tensors by their bytes, dicts and sequences entry by entry, anything else by repr."""
    if isinstance(value, torch.Tensor):
        h.update(f"{key}|{value.dtype}|{tuple(value.shape)}|".encode())
        h.update(value.detach().reshape(-1).contiguous().view(torch.uint8).numpy().tobytes())
    elif isinstance(value, dict):
        for k, v in value.items():
            _feed_tree(h, f"{key}.{k}", v)
    elif isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _feed_tree(h, f"{key}.{i}", v)
    else:
        h.update(f"{key}|{value!r}|".encode())


def envs():
    """``(name, env factory)`` of every case."""
    for name, ov in CASES.items():
        cfg = load(["episode.steps=30", *ov])
        kw = {"detector": {"threshold": 1.0, "sigma": 1.0}} if "detector=cusum" in ov else {}
        yield name, (lambda cfg=cfg, kw=kw: make_env(cfg, B, attacks=list(cfg.train.attacks), **kw))
    for a in SINGLE:
        cfg = load(["episode.steps=30", "channel=lossy", f"attack={a}"])
        yield f"attack {a}", (lambda cfg=cfg: make_env(cfg, B))
    cfg = load(["episode.steps=30", "channel=lossy"])
    yield (
        "seed set",
        (lambda cfg=cfg: make_env(cfg, 3, seeds=[0, 1], attacks=list(cfg.train.attacks))),
    )
    groups = [load([f"attack={a}"]).attack for a in ("noise", "dos")]
    yield (
        "scenario groups",
        (lambda cfg=cfg: make_env(cfg, 3, seeds=[3, 4], attacks=None, attack_groups=groups)),
    )

    def train_env(critic):
        from cps_bench.agents.training import make_train_env

        return make_train_env(
            load(
                [
                    "algo=ppo",
                    "episode.steps=30",
                    "channel=lossy",
                    "train.num_envs=6",
                    f"algo.critic={critic}",
                ]
            )  # fmt: skip
        )

    for critic in ("actor_obs", "privileged"):
        yield f"training env {critic}", (lambda c=critic: train_env(c))


OLD_NAMES = {" [shortcuts on]": " [step]", " [shortcuts off]": " [torchrl step]"}


def compare(new: dict, old: dict) -> tuple[list[str], list[str]]:
    """``(moved, missing)``: the cases whose digest differs from (or is not in) ``old``, and
    the cases of ``old`` that ``new`` lacks (``old``'s names of :data:`OLD_NAMES` read as
    the new ones)."""
    renamed = {}
    for k, v in old.items():
        for a, b in OLD_NAMES.items():
            if k.endswith(a):
                k = k[: -len(a)] + b
        renamed[k] = v
    return [k for k in new if renamed.get(k) != new[k]], [k for k in renamed if k not in new]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=None, help="write the digests (JSON)")
    ap.add_argument("--against", type=Path, default=None, help="compare with a saved run")
    args = ap.parse_args()
    torch.set_num_threads(1)
    result = {}
    for name, make in envs():
        for step, wrap in (("step", None), ("torchrl step", torchrl_step)):
            env = make() if wrap is None else wrap(make())
            key = f"{name} [{step}]"
            result[key] = digest(env)
            print(f"{result[key][:16]}  {key}", flush=True)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.out}")
    if args.against is not None:
        moved, missing = compare(result, json.loads(args.against.read_text()))
        for k in moved:
            print(f"MOVED   {k}")
        for k in missing:
            print(f"MISSING {k}")
        print(f"{len(result) - len(moved)}/{len(result)} digests unchanged against {args.against}")
        if moved or missing:
            sys.exit(1)


if __name__ == "__main__":
    main()
