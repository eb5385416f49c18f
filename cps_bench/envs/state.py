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

The environment itself, its step and its state dict, is :class:`cps_bench.envs.step.CPSEnv`.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import nn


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
