"""The floor of TorchRL's step machinery for ``make_env``'s environment: same specs and keys, no work.

``benchmarks/bench_env.py`` times these beside the real environment and the numpy kernel:
what ``step_and_maybe_reset`` costs when the plant and the transforms compute nothing.

* :func:`floor_env` - one ``EnvBase`` with the full environment's specs whose ``_step``
  returns every key of the full environment's step (fixed tensors, fresh ``TensorDict``
  containers as the plant builds them) and signals ``done`` every ``episode.steps`` steps,
  so ``maybe_reset`` resets as often as in the real environment;
* :func:`floor_transformed_env` - the same as a ``TransformedEnv``: a base env with the
  plant's keys and one no-op transform per transform of the real environment (same
  in/out keys, same spec changes), each setting its output keys to fixed tensors.

Neither draws random numbers or does arithmetic; their time is the fixed cost of the
TensorDict traffic, ``step_mdp`` and the reset check that any environment with these keys
pays through TorchRL's public step.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Compose, EnvBase, Transform, TransformedEnv


def _nest(flat: dict, batch_size, device) -> dict:
    """``{("a", "b"): t}`` as nested dicts whose inner levels are TensorDicts of the batch."""
    out: dict = {}
    for key, value in flat.items():
        if isinstance(key, tuple):
            out.setdefault(key[0], {})[key[1]] = value
        else:
            out[key] = value
    return {
        k: TensorDict._new_unsafe(v, batch_size=batch_size, device=device)
        if isinstance(v, dict)
        else v
        for k, v in out.items()
    }


class _FloorBase(EnvBase):
    """Returns ``step_keys`` (fixed tensors) from ``_step``; done every ``n_steps`` steps."""

    def __init__(self, specs: EnvBase, step_keys: dict, reset_keys: dict, n_steps: int):
        super().__init__(batch_size=specs.batch_size, device=specs.device)
        self.observation_spec = specs.observation_spec.clone()
        self.action_spec = specs.action_spec.clone()
        self.reward_spec = specs.reward_spec.clone()
        self.done_spec = specs.done_spec.clone()
        B = specs.batch_size
        self._step_keys, self._reset_keys = step_keys, reset_keys
        self._false = torch.zeros((*B, 1), dtype=torch.bool)
        self._true = torch.ones((*B, 1), dtype=torch.bool)
        self.n_steps, self.k = int(n_steps), 0

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.k += 1
        last = self._true if self.k >= self.n_steps else self._false
        out = _nest(self._step_keys, self.batch_size, self.device)
        out.update(done=last, terminated=self._false, truncated=last)
        return TensorDict._new_unsafe(out, batch_size=self.batch_size, device=self.device)

    def _reset(self, tensordict: TensorDictBase | None, **kwargs) -> TensorDictBase:
        self.k = 0
        out = _nest(self._reset_keys, self.batch_size, self.device)
        out.update(done=self._false, terminated=self._false, truncated=self._false)
        return TensorDict._new_unsafe(out, batch_size=self.batch_size, device=self.device)

    def _set_seed(self, seed: int | None) -> None:
        pass


class _FloorTransform(Transform):
    """Sets ``outputs`` (forward) and ``inv_outputs`` (inverse) to fixed tensors.

    The spec changes are the real transform's (``like``), so the keys and specs match.
    """

    def __init__(self, like: Transform, outputs: dict, inv_outputs: dict, reward: dict):
        super().__init__(
            in_keys=list(like.in_keys),
            out_keys=list(like.out_keys),
            in_keys_inv=list(like.in_keys_inv),
            out_keys_inv=list(like.out_keys_inv),
        )
        self._like = [like]  # not a submodule
        self._outputs, self._inv_outputs, self._reward = outputs, inv_outputs, reward

    def transform_observation_spec(self, observation_spec):
        return self._like[0].transform_observation_spec(observation_spec)

    def transform_action_spec(self, action_spec):
        return self._like[0].transform_action_spec(action_spec)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        for key, value in self._outputs.items():
            next_tensordict.set(key, value)
        return next_tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        next_tensordict = self._call(next_tensordict)
        for key, value in self._reward.items():
            next_tensordict.set(key, value)
        return next_tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        for key, value in self._inv_outputs.items():
            tensordict.set(key, value)
        return tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return self._call(tensordict_reset)


def _leaves(td: TensorDictBase, keys) -> dict:
    return {k: td.get(k).clone() for k in keys}


def _sample(env) -> tuple[TensorDictBase, TensorDictBase]:
    """A reset and a step output of ``env`` (the values the floors return)."""
    reset = env.reset()
    reset.set("action", env.action_spec.zero())
    step = env.step(reset.clone())
    return reset, step["next"]


DONE = ("done", "terminated", "truncated")


def floor_env(env: EnvBase, n_steps: int) -> EnvBase:
    """One ``EnvBase`` with ``env``'s specs returning all of its step keys; no transforms."""
    reset, nxt = _sample(env)
    obs = [k for k in env.observation_spec.keys(True, True)]
    step_keys = _leaves(nxt, [*obs, "reward"])
    return _FloorBase(env, step_keys, _leaves(reset, obs), n_steps)


def floor_transformed_env(env: TransformedEnv, n_steps: int) -> TransformedEnv:
    """A ``TransformedEnv``: the plant's keys from a base env, one no-op transform per transform."""
    reset, nxt = _sample(env)
    base = env.base_env
    obs = list(base.observation_spec.keys(True, True))
    floor_base = _FloorBase(base, _leaves(nxt, obs), _leaves(reset, obs), n_steps)
    transforms = []
    seen = set(obs) | set(DONE)
    for t in env.transform:
        spec = t.transform_observation_spec(base.observation_spec.clone())
        added = [k for k in spec.keys(True, True) if k not in seen]
        seen |= set(added)
        outputs = _leaves(nxt, [*added, *[k for k in t.out_keys if k not in added]])
        outputs.pop("reward", None)
        inv = {
            k: torch.zeros((*env.batch_size, 1), dtype=base.action_spec.dtype)
            for k in t.out_keys_inv
        }
        reward = {"reward": nxt.get("reward").clone()} if "reward" in t.out_keys else {}
        transforms.append(_FloorTransform(t, outputs, inv, reward))
    return TransformedEnv(floor_base, Compose(*transforms))
