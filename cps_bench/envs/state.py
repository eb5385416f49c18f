"""Per-episode state of the environment's components, the TorchRL way: registered buffers.

Every component (plant, channel, attack, detector, controller wrapper, reward) keeps the
state that lives across steps in registered buffers, so ``env.state_dict()`` holds the
whole state of an environment built by :func:`cps_bench.controllers.assembly.make_env` (including its
random generator) and ``env.load_state_dict()`` puts it back: a second environment loaded
with the state of the first continues with identical tensordicts.

* :class:`BufferState` is the hot-path access: ``st = BufferState(module)`` then
  ``st.x`` reads and ``st.x = v`` replaces the buffer ``x``. Its ``__dict__`` *is* the
  module's buffer dict, so both are plain attribute operations (``nn.Module.__setattr__``
  costs microseconds per call, which adds up over a step).
* :func:`reset_mask` is the one reading of TorchRL's ``"_reset"`` entry.
* :class:`CPSEnv` is the ``TransformedEnv`` whose state dict also holds the base env's, and
  whose step takes shortcuts that give TorchRL's tensordicts bit for bit (the fast step over
  the standard chain, :class:`FastStepMDP`, the kept batch size and device).
"""

from __future__ import annotations

import functools
from collections import OrderedDict

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.envs import Transform, TransformedEnv


class BufferState:
    """Attribute view of a module's registered buffers: the state *is* the buffers.

    Register a buffer first (``module.register_buffer(name, tensor)``); afterwards
    ``st.name = tensor`` replaces it (the tensor handed out before stays valid: state is
    replaced, not mutated in place, except where a component says so).

    Examples:
        >>> m = nn.Module()
        >>> m.register_buffer("x", torch.zeros(2))
        >>> st = BufferState(m)
        >>> st.x = st.x + 1
        >>> m.state_dict()["x"]
        tensor([1., 1.])
    """

    def __init__(self, module: nn.Module):
        self.__dict__ = module._buffers

    # copies and pickles keep the view on the copied module's buffer dict (the memo of
    # deepcopy hands out the same copied dict to the module and to its view)
    def __getstate__(self) -> dict:
        return self.__dict__

    def __setstate__(self, state: dict) -> None:
        self.__dict__ = state


class FreshOnLoad:
    """Mixin for a module with :class:`BufferState`: ``load_state_dict`` gives it new tensors.

    ``nn.Module`` copies a loaded state into the existing buffers in place; a buffer may be
    the very tensor a tensordict handed out earlier holds, or another buffer of the same
    step holds (e.g. the reward's ``u_prev`` is the controller's ``u``). The buffers are
    cloned before the copy, so loading changes nothing outside this module.
    """

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name, buf in self._buffers.items():
            if buf is not None:
                self._buffers[name] = buf.clone()
        return super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


class RunningStatistics:
    """Marker of a module with running statistics that a step updates, or reads ``frozen``:
    the observation normalisers of the controller wrappers
    (:class:`cps_bench.controllers.base.RunningNorm`). The step compiled ahead of time
    (:mod:`cps_bench.envs.aot`) finds them by this class (the environment never imports
    the controllers)."""


def register_state(module: nn.Module, **tensors: torch.Tensor) -> BufferState:
    """Register ``tensors`` as buffers of ``module`` and return the view over its buffers."""
    for name, value in tensors.items():
        module.register_buffer(name, value)
    return BufferState(module)


def reset_mask(tensordict: TensorDictBase | None, batch: int) -> torch.Tensor:
    """The episodes a reset restarts, ``[batch]`` bool: TorchRL's ``"_reset"`` or all of them.

    Examples:
        >>> reset_mask(None, 3)
        tensor([True, True, True])
    """
    mask = partial_reset(tensordict, batch)
    return torch.ones(batch, dtype=torch.bool) if mask is None else mask


def partial_reset(tensordict: TensorDictBase | None, batch: int) -> torch.Tensor | None:
    """Like :func:`reset_mask`, but ``None`` when every episode restarts (no ``"_reset"``)."""
    mask = None if tensordict is None else tensordict.get("_reset", None)
    return None if mask is None else mask.reshape(batch)


BASE_PREFIX = "base_env."


class CPSEnv(TransformedEnv):
    """A ``TransformedEnv`` whose ``state_dict`` holds the base env's state too.

    ``TransformedEnv.state_dict`` holds the transforms' state only; the plant (the base
    env) keeps its per-episode state and the random generator shared by every component,
    so its state dict is added under ``base_env.``.
    """

    # (channel, attack, controller wrapper, reward) when the chain is the standard one and
    # the step may skip TorchRL's transform machinery (set by ``cps_bench.controllers.assembly``)
    fast_chain: tuple | None = None
    # False turns every shortcut off (on an env, or on the class for every env): the fast
    # step, FastStepMDP and the kept batch_size and device; TorchRL's own step, e.g. to
    # compare (measured in docs/history.md)
    shortcuts: bool = True
    # step_and_maybe_reset's move to the next root through FastStepMDP (False: TorchRL's)
    fast_step_mdp: bool = True

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The step of :attr:`fast_chain` on tensors, or ``TransformedEnv``'s.

        Both give the same tensordict, bit for bit (the fast one computes the same values in
        the same order, without the transforms' tensordict traffic); an input that carries
        a ``"next"`` or ``"_step"`` entry always takes ``TransformedEnv``'s step.
        """
        plan = self._fast_plan()
        if (
            plan is None
            or type(tensordict) is not TensorDict
            or "next" in tensordict._tensordict
            or "_step" in tensordict._tensordict
        ):
            return super()._step(tensordict)
        (channel, attack, ctrl, reward), extras, bs, dev = plan
        inputs = (
            tensordict.get("y_meas"),
            tensordict.get(("ref", "r")),
            tensordict.get(("plant", "k")),
            tensordict.get("action") if ctrl.tunable else None,
        )
        core = self.__dict__.get("_compiled_core")
        pieces = self._fast_core(*inputs) if core is None else core(*inputs)
        return self._fast_out(tensordict, pieces, plan)

    def _fast_core(self, y0, r0, k0, action) -> tuple:
        """The numbers of the fast step: ``(u, values, ref, truncated, y, active, obs, r)``
        from the root's measurement, reference, step index and action (``None`` for a wrapper
        that is not tuned); it moves the components' state on. A pure function of tensors
        and the components' buffers, so that it can be compiled (``cps_bench.envs.aot``)."""
        channel, attack, ctrl, reward = self.fast_chain
        plant = self.base_env
        # the inverse path: the wrapper's command, then an actuator attack on it
        u = ctrl.command(y0, r0, action).unsqueeze(-1)
        u = attack.commanded(k0, u)
        u_cmd = u
        u, d, truncated = plant.advance_step(u)
        values, ref = plant.output_values(u, plant.time_constant(), d)
        k = values["k"]
        # the measurement path: channel, sensor attack, observation, reward
        y, active = attack.observed(k, channel.measure(k, values["y"]))
        obs = ctrl.observed(y, ref["r"], ref["s"])
        r = reward.reward(r0 - y0, ref["r"] - y, ctrl.st.u, truncated.reshape(plant.num_envs))
        return u_cmd, values, ref, truncated, y, active, obs, r

    def _fast_out(self, tensordict: TensorDictBase, pieces: tuple, plan: tuple) -> TensorDictBase:
        """The step's output tensordict from :meth:`_fast_core`'s ``pieces``."""
        (channel, attack, ctrl, reward), extras, bs, dev = plan
        u, values, ref, truncated, y, active, obs, r = pieces
        if extras:  # what their _step sees as the input: the root with the plant's command
            tensordict = tensordict.clone(False).set("action", u)
        # every value below is a tensor or a TensorDict: nested=False skips the check for
        # dicts to nest (half of _new_unsafe's 1.6 µs an entry set)
        new = functools.partial(TensorDict._new_unsafe, batch_size=bs, device=dev, nested=False)
        out = {
            "plant": new(values),
            "ref": new(ref),
            "reward": r.unsqueeze(-1),
            "done": truncated,
            "terminated": torch.zeros_like(truncated),
            "truncated": truncated.clone(),
            "y_meas": y,
            "attack": new({"active": active, "id": attack.ids}),
        }
        entries = obs.pop("controller")
        out.update(obs)
        out["controller"] = new(entries)
        out = new(out)
        for t in extras:  # transforms appended after the reward (e.g. RewardSum)
            out = t._step(tensordict, out)
        return out

    def _fast_plan(self) -> tuple | None:
        """``(fast_chain, extras, batch_size, device)`` while the transforms are
        :attr:`fast_chain` followed by transforms without an inverse path (``extras``, run as
        ``TransformedEnv`` runs them), else ``None``; recomputed when the transforms change
        (``TransformedEnv``'s ``batch_size`` and ``device`` cost about 9 µs a read)."""
        chain = self.fast_chain
        if chain is None or not self.shortcuts:
            return None
        key = self._chain_key()
        cached = self.__dict__.get("_plan")
        if cached is not None and cached[0] == key:
            return cached[1]
        ts, plan = list(self.transform), None
        if len(ts) >= len(chain) and all(a is b for a, b in zip(ts, chain)):
            extras = list(ts[len(chain) :])
            if all(not t.in_keys_inv and type(t)._inv_call is Transform._inv_call for t in extras):
                plan = (chain, extras, self.batch_size, self.device)
        self.__dict__["_plan"] = (key, plan)
        return plan

    # TransformedEnv's batch_size and device ask every transform, about 9 µs a read, and a
    # step reads them five times: kept while the base env and the transforms stay the same
    # (a plant's batch size and device are fixed when it is built)
    @property
    def batch_size(self) -> torch.Size:
        return self._shape()[0]

    @batch_size.setter
    def batch_size(self, value) -> None:
        TransformedEnv.batch_size.fset(self, value)

    @property
    def device(self):
        return self._shape()[1]

    @device.setter
    def device(self, value) -> None:
        TransformedEnv.device.fset(self, value)

    def _chain_key(self) -> tuple | None:
        """The identities of the base env, the Compose and each transform (``None`` while
        the env is being built): what the cached plan, batch size and device depend on."""
        mods = self.__dict__.get("_modules", {})
        base, compose = mods.get("base_env"), mods.get("_transform")
        if base is None or compose is None:
            return None
        ts = compose._modules.get("transforms")
        return (id(base), id(compose), *map(id, ts._modules.values() if ts is not None else ()))

    def _shape(self) -> tuple:
        key = self._chain_key() if self.shortcuts else None
        if key is None:  # building, or the shortcuts are off
            return TransformedEnv.batch_size.fget(self), TransformedEnv.device.fget(self)
        cached = self.__dict__.get("_shape_cache")
        if cached is None or cached[0] != key:
            shape = (TransformedEnv.batch_size.fget(self), TransformedEnv.device.fget(self))
            cached = self.__dict__["_shape_cache"] = (key, shape)
        return cached[1]

    @property
    def _step_mdp(self):
        generic = TransformedEnv._step_mdp.fget(self)
        if not (self.fast_step_mdp and self.shortcuts):
            return generic
        fast = self.__dict__.get("_fast_mdp")
        if fast is None or fast.generic is not generic:  # specs changed: a new generic one
            fast = self.__dict__["_fast_mdp"] = FastStepMDP(generic)
        return fast

    def _reset(self, tensordict=None, **kwargs):
        out = super()._reset(tensordict, **kwargs)
        core = self.__dict__.get("_compiled_core")
        if core is not None:  # a reset may change what the compiled step read at its trace
            core.after_reset()
        return out

    def compile(self, **kwargs):
        """Refused: TorchRL's ``compile`` (and ``compile=`` at construction) of this env's step.

        Measured with torch 2.13 and TorchRL 0.15 (docs/history.md), the
        compiled ``step_and_maybe_reset`` splits into about 20 graphs (the generator's draws,
        the controller's compute timing, data-dependent branches), is slower than the eager
        step, and gives other observations: ``torch.compile`` loses the updates of the
        running normaliser's count, both the Python float it keeps (once dynamo makes it
        dynamic) and its 0-dim float64 buffer (an in-place ``add_``). Use the eager step
        (its shortcuts are on by default), or the step compiled ahead of time
        (``cps_bench.envs.aot.compile_ahead``), which gives the eager step's results.
        """
        raise NotImplementedError(
            "CPSEnv.compile: torch.compile of the environment's step is refused: it gives "
            "other observations (the updates of the normaliser's count are lost) and runs "
            "slower than the eager step (docs/history.md); step it eagerly "
            "or compile it ahead of time (cps_bench.envs.aot.compile_ahead)"
        )

    def state_dict(self, *args, **kwargs) -> OrderedDict:
        out = OrderedDict(
            (BASE_PREFIX + k, v) for k, v in self.base_env.state_dict(*args, **kwargs).items()
        )
        out.update(self.transform.state_dict(*args, **kwargs))
        return out

    def load_state_dict(self, state_dict, **kwargs) -> None:
        base = OrderedDict(
            (k[len(BASE_PREFIX) :], v) for k, v in state_dict.items() if k.startswith(BASE_PREFIX)
        )
        rest = OrderedDict((k, v) for k, v in state_dict.items() if not k.startswith(BASE_PREFIX))
        self.base_env.load_state_dict(base, **kwargs)
        self.transform.load_state_dict(rest, **kwargs)
        core = self.__dict__.get("_compiled_core")
        if core is not None:
            core.after_reset()


class FastStepMDP:
    """TorchRL's ``_StepMDP`` (the root of step ``t+1`` from the output of step ``t``) on
    the entries' dicts directly, for plain ``TensorDict`` inputs; anything else goes to it.

    The root keeps every entry of step ``t``'s root but ``"next"``, the done, reset and
    reward keys (nested entries shallow-copied), then takes the observation and done
    entries of ``"next"``: a nested entry is the root's one updated with them. Key order,
    values and batch sizes are those ``_StepMDP`` gives (tests/envs/test_fast_step.py).

    Args:
        generic: the environment's ``_StepMDP`` (keep other entries, drop the reward, keep
            the action): what is replicated and what takes the inputs not covered.
    """

    def __init__(self, generic):
        self.generic = generic
        excl, take = generic.exclude_from_root, generic.keys_from_next
        flat = all(v is None for v in excl.values()) and all(
            v is None or all(w is None for w in v.values()) for v in take.values()
        )
        ok = generic.keep_other and not generic.exclude_action and flat
        self.exclude = frozenset(excl) if ok else None
        self.take = [(k, None if v is None else list(v)) for k, v in take.items()]
        self.nested = frozenset(k for k, v in self.take if v is not None)

    def __call__(self, tensordict):
        if self.exclude is None or type(tensordict) is not TensorDict:
            return self.generic(tensordict)
        src = tensordict._tensordict
        nxt = src.get("next")
        if type(nxt) is not TensorDict:
            return self.generic(tensordict)
        new = TensorDict._new_unsafe
        out = {}
        for key, value in src.items():
            if key not in self.exclude:
                # a plain TensorDict that "next" updates is rebuilt below from its entries
                if type(value) is torch.Tensor or (
                    type(value) is TensorDict and key in self.nested
                ):
                    out[key] = value
                else:
                    out[key] = value.copy()
        nsrc = nxt._tensordict
        for key, leaves in self.take:
            value = nsrc.get(key)
            if value is None:
                if leaves is not None and key in out and out[key] is src.get(key):
                    out[key] = out[key].copy()  # kept from the root: a copy, as _StepMDP's
                continue
            if leaves is None:
                out[key] = value if type(value) is torch.Tensor else value.copy()
                continue
            base = out.get(key)
            if type(value) is not TensorDict or (base is not None and type(base) is not TensorDict):
                return self.generic(tensordict)
            same = base is not None and base.batch_size == value.batch_size
            entries = dict(base._tensordict) if same else {}
            if any(type(v) is not torch.Tensor for v in entries.values()):
                entries = dict(base.copy()._tensordict)  # nested below: _StepMDP's copy
            vsrc = value._tensordict
            for leaf in leaves:
                v = vsrc.get(leaf)
                if v is not None:
                    if type(v) is not torch.Tensor:
                        return self.generic(tensordict)
                    entries[leaf] = v
            dev = base.device if same else value.device
            out[key] = new(entries, batch_size=value.batch_size, device=dev, nested=False)
        # tensors and TensorDicts only (nothing to nest): nested=False, as above
        return new(out, batch_size=tensordict.batch_size, device=tensordict.device, nested=False)
