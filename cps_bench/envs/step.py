"""The environment's step: one driver over the closed loop's components.

:class:`CPSEnv` is the ``TransformedEnv`` that :func:`cps_bench.controllers.assembly.make_env`
builds: the plant is its base env, the channel, attack, detector, controller wrapper and
reward are its transforms. Every one of those transforms is a :class:`Component`: it
reads and writes the step's entries with ``get`` and ``set`` only, in its TorchRL methods
``_inv_call`` (the inverse path: from the agent's action to the plant's input) and
``_step`` (the measurement path: from the plant's output to the agent's observation and
reward). The step drives those same methods, in TorchRL's order (the inverse path last
transform first, then the plant, then each transform in order), on two light containers
instead of TensorDicts:

* :class:`Root`, step ``t``'s input as the inverse path changes it (the entries it sets
  are kept beside the input, which stays unchanged, as ``TransformedEnv``'s clone keeps it);
* :class:`Entries`, the output being built, as nested plain dicts.

The output TensorDict is assembled once at the end. So the step is TorchRL's transform
step, bit for bit (``tests/envs/test_step_driver.py`` compares them on every
configuration), without a TensorDict per transform. A transform that is not a component
(``RewardSum``, ``PrivilegedInfo``, one a user appends or inserts) gets real TensorDicts
at its place in the chain, from there on, and runs as ``TransformedEnv`` runs it; an input
that carries ``"next"`` or ``"_step"`` (TorchRL's preset merge and partial steps) takes
``TransformedEnv``'s own step.

:class:`FastStepMDP` is the move to the next root (TorchRL's ``_StepMDP``) on the
entries' dicts; ``batch_size`` and ``device`` are kept while the transforms stay the same.
"""

from __future__ import annotations

from collections import OrderedDict

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs import Transform, TransformedEnv

__all__ = ["CPSEnv", "Component", "Entries", "FastStepMDP", "Root"]

BASE_PREFIX = "base_env."
_MISSING = object()


class Component:
    """Mixin of a transform the step drives on :class:`Root` / :class:`Entries`.

    A component's ``_inv_call(tensordict)`` and ``_step(tensordict, next_tensordict)`` (or
    ``_call(next_tensordict)``, which ``Transform._step`` calls) use ``get(key[, default])``
    and ``set(key, value)`` of their arguments and nothing else, so that they run alike on
    TensorDicts (TorchRL's ``TransformedEnv`` step, a user's own chain) and on the step's
    containers. ``has_inverse`` says whether its ``_inv_call`` does anything (the step
    skips it otherwise).
    """

    has_inverse: bool = True


class Root:
    """Step ``t``'s input while the inverse path runs: the input TensorDict, unchanged, and
    the entries the components set (what ``TransformedEnv``'s shallow clone would hold)."""

    __slots__ = ("td", "new", "read")

    def __init__(self, td: TensorDictBase):
        self.td = td
        self.new: dict = {}  # the entries set
        self.read: dict = {}  # the input's entries read so far (a read costs about 1 µs)

    def get(self, key, default=_MISSING):
        value = self.new.get(key, _MISSING)
        if value is not _MISSING:
            return value
        value = self.read.get(key, _MISSING)
        if value is not _MISSING:
            return value
        if default is _MISSING:
            value = self.read[key] = self.td.get(key)
        else:
            value = self.td.get(key, default)
        return value

    def set(self, key, value):
        self.new[key] = value
        return self

    def tensordict(self) -> TensorDictBase:
        """The input with the entries set on it: the ``tensordict`` a transform's ``_step``
        sees in ``TransformedEnv`` (a shallow copy; the input is left as it was)."""
        if not self.new:
            return self.td
        td = self.td.clone(False)
        for key, value in self.new.items():
            td.set(key, value)
        return td


class Entries:
    """The step's output while the components build it: nested plain dicts of tensors,
    read and written like a TensorDict (``get``, ``set``; a nested key is a tuple)."""

    __slots__ = ("d",)

    def __init__(self, d: dict):
        self.d = d

    def get(self, key, default=_MISSING):
        try:
            if type(key) is str:
                return self.d[key]
            if len(key) == 2:
                return self.d[key[0]][key[1]]
            value = self.d
            for k in key:
                value = value[k]
            return value
        except KeyError:
            if default is _MISSING:
                raise KeyError(f"key {key!r} not found in the step's output") from None
            return default

    def set(self, key, value):
        if type(key) is str:
            self.d[key] = value
            return self
        d = self.d
        if len(key) == 2:
            sub = d.get(key[0])
            if sub is None:
                sub = d[key[0]] = {}
            sub[key[1]] = value
            return self
        for k in key[:-1]:
            sub = d.get(k)
            if sub is None:
                sub = d[k] = {}
            d = sub
        d[key[-1]] = value
        return self

    def tensordict(self, batch_size, device) -> TensorDict:
        """The entries as one TensorDict of the batch shape (no re-validation: every entry
        is a tensor or a TensorDict of that batch, built by the step)."""
        return _nest(self.d, batch_size, device)


def _nest(d: dict, batch_size, device) -> TensorDict:
    for k, v in d.items():
        if type(v) is dict:
            d[k] = _nest(v, batch_size, device)  # the dicts are the step's own: nested in place
    # tensors and TensorDicts only: nested=False skips the check for dicts to nest (about
    # half of _new_unsafe's time per entry)
    return TensorDict._new_unsafe(d, batch_size=batch_size, device=device, nested=False)


def _has_inverse(t: Transform) -> bool:
    if isinstance(t, Component):
        return t.has_inverse
    return bool(t.in_keys_inv) or type(t)._inv_call is not Transform._inv_call


class CPSEnv(TransformedEnv):
    """The closed loop's env: a ``TransformedEnv`` stepped by one driver (module docstring),
    whose ``state_dict`` holds the base env's state too.

    ``TransformedEnv.state_dict`` holds the transforms' state only; the plant (the base
    env) keeps its per-episode state and the random generator shared by every component,
    so its state dict is added under ``base_env.``.
    """

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The driver's step (module docstring); an input that is not a plain TensorDict or
        that carries ``"next"`` or ``"_step"`` takes ``TransformedEnv``'s."""
        if (
            type(tensordict) is not TensorDict
            or "next" in tensordict._tensordict
            or "_step" in tensordict._tensordict
        ):
            return super()._step(tensordict)
        ts, inverse, forward, light, bs, dev = self._plan()
        root: Root | TensorDictBase = Root(tensordict)
        for i, inv in inverse:  # the inverse path: the last transform first
            if light[i] and type(root) is Root:
                inv(root)
            else:  # a transform that is not a component: a real TensorDict from here on
                if type(root) is Root:
                    root = root.tensordict().clone(False)
                root = inv(root)
        out: Entries | TensorDictBase = Entries(self.base_env.step_entries(root.get("action")))
        seen = None  # the input as a TensorDict, for the transforms that are not components
        for i, (t, call) in enumerate(forward):  # the measurement path
            if light[i] and type(out) is Entries:
                if call is None:
                    t._step(root, out)
                else:  # Transform._step is _call
                    call(out)
            else:
                if type(out) is Entries:
                    out = out.tensordict(bs, dev)
                if seen is None:
                    seen = root.tensordict() if type(root) is Root else root
                out = t._step(seen, out)
        if type(out) is Entries:
            out = out.tensordict(bs, dev)
        return out

    def _plan(self) -> tuple:
        """``(transforms, inverse path, measurement path, component flags, batch_size,
        device)``, recomputed
        when the transforms change (``TransformedEnv``'s ``batch_size`` and ``device`` cost
        about 9 µs a read)."""
        key = self._chain_key()
        cached = self.__dict__.get("_plan_cache")
        if cached is not None and cached[0] == key:
            return cached[1]
        ts = tuple(self.transform)
        inverse = tuple(
            (i, ts[i]._inv_call) for i in reversed(range(len(ts))) if _has_inverse(ts[i])
        )
        # TorchRL's Transform._step calls _call: a transform that keeps it is called there
        forward = tuple(
            (t, t._call if type(t)._step is Transform._step else None) for t in ts
        )  # fmt: skip
        light = tuple(isinstance(t, Component) for t in ts)
        plan = (ts, inverse, forward, light, self.batch_size, self.device)
        self.__dict__["_plan_cache"] = (key, plan)
        return plan

    # TransformedEnv's batch_size and device ask every transform, about 9 µs a read, and a
    # step reads them five times: kept while the base env and the transforms stay the same
    # (a plant's batch size and device are fixed when it is built)
    @property
    def batch_size(self):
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
        key = self._chain_key()
        if key is None:  # being built
            return TransformedEnv.batch_size.fget(self), TransformedEnv.device.fget(self)
        cached = self.__dict__.get("_shape_cache")
        if cached is None or cached[0] != key:
            shape = (TransformedEnv.batch_size.fget(self), TransformedEnv.device.fget(self))
            cached = self.__dict__["_shape_cache"] = (key, shape)
        return cached[1]

    @property
    def _step_mdp(self):
        generic = TransformedEnv._step_mdp.fget(self)
        fast = self.__dict__.get("_fast_mdp")
        if fast is None or fast.generic is not generic:  # specs changed: a new generic one
            fast = self.__dict__["_fast_mdp"] = FastStepMDP(generic)
        return fast

    def compile(self, **kwargs):
        """Refused: TorchRL's ``compile`` (and ``compile=`` at construction) of this env's step.

        Measured with torch 2.13 and TorchRL 0.15 (docs/history.md), the compiled
        ``step_and_maybe_reset`` splits into about 20 graphs (the generator's draws, the
        controller's compute timing, data-dependent branches), is slower than the eager
        step, and gives other observations: ``torch.compile`` loses the updates of the
        running normaliser's count, both the Python float it keeps (once dynamo makes it
        dynamic) and its 0-dim float64 buffer (an in-place ``add_``).
        """
        raise NotImplementedError(
            "CPSEnv.compile: torch.compile of the environment's step is refused: it gives "
            "other observations (the updates of the normaliser's count are lost) and runs "
            "slower than the eager step (docs/history.md); step it eagerly"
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


class FastStepMDP:
    """TorchRL's ``_StepMDP`` (the root of step ``t+1`` from the output of step ``t``) on
    the entries' dicts directly, for plain ``TensorDict`` inputs; anything else goes to it.

    The root keeps every entry of step ``t``'s root but ``"next"``, the done, reset and
    reward keys (nested entries shallow-copied), then takes the observation and done
    entries of ``"next"``: a nested entry is the root's one updated with them. Key order,
    values and batch sizes are those ``_StepMDP`` gives (tests/envs/test_step_driver.py).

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
