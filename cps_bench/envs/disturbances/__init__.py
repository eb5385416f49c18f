"""Process disturbances: unmeasured loads on the plant, one registered module per kind.

A kind (``disturbance.kinds``; the options of ``disturbance=`` select a set of them) draws,
at every reset, the load of each episode over the whole episode from its own random stream
(``disturbance.<kind>``), in **output units**: a load ``a`` moves the output by ``a`` at rest.
:class:`Disturbance` sums the kinds and divides by the plant's nominal gain, so the table
it holds is in input units: the load enters the plant as ``u_k + d_k`` after the input's
saturation (a disturbance on the process, not on the actuator). Nothing of it is visible
to a controller, a detector or the actor: the plant writes the load that acted in the step
that led to its output as ``("plant", "d")``, ground truth for the trajectories and the
privileged critic. The model is in docs/model.md (Disturbances).

Registering a kind (the module's last lines)::

    DISTURBANCES.register("step", schema=StepParams, impl=LoadSteps, order=10)
"""

from __future__ import annotations

import torch
from torch import nn

from cps_bench.config.registry import DISTURBANCES
from cps_bench.envs.draws import Draws
from cps_bench.envs.state import FreshOnLoad


class DisturbanceKind(nn.Module):
    """One kind of disturbance: the load of every episode, drawn at a reset.

    Subclasses implement :meth:`table`.

    Args:
        params: the kind's parameters (its registered schema, ``disturbance.<name>``).
        name: its registered name (its stream is ``disturbance.<name>``).
        n_steps: episode length N.
        Ts: sampling time.
        num_envs: batch size.
        draws: the environment's source of randomness.
    """

    def __init__(self, params, *, name: str, n_steps: int, Ts: float, num_envs: int, draws):
        super().__init__()
        self.params, self.name = params, name
        self.n_steps, self.Ts, self.num_envs, self.draws = int(n_steps), float(Ts), num_envs, draws

    def draw_name(self, what: str) -> str:
        return f"disturbance.{self.name}.{what}"

    def uniform(self, what: str, shape: tuple[int, ...]) -> torch.Tensor:
        """U[0, 1) from this kind's stream, float64."""
        return self.draws.uniform(self.draw_name(what), shape).double()

    def normal(self, what: str, shape: tuple[int, ...]) -> torch.Tensor:
        """N(0, 1) from this kind's stream, float64."""
        return self.draws.normal(self.draw_name(what), shape).double()

    def table(self) -> torch.Tensor:
        """The load of every episode of the batch at steps ``0 .. N``, ``[B, N + 1]`` float64,
        in output units (the load acting with the input of step ``k`` is column ``k``)."""
        raise NotImplementedError


class Disturbance(FreshOnLoad, nn.Module):
    """The configured kinds' loads summed, in input units, per episode and step.

    Args:
        cfg: the disturbance config (``kinds`` and one parameter node per registered kind).
        n_steps: episode length N.
        Ts: sampling time.
        gain: the plant's nominal steady-state gain (output units per input unit).
        num_envs: batch size.
        draws: the environment's source of randomness.
        dtype: floating dtype of the table.

    Examples:
        >>> from cps_bench.config.schema import load
        >>> cfg = load(["disturbance=step"])
        >>> d = Disturbance(cfg.disturbance, n_steps=300, Ts=0.1, gain=1.5, num_envs=4,
        ...                 draws=Draws(0))
        >>> d.reset(torch.ones(4, dtype=torch.bool)); d.table.shape
        torch.Size([4, 301])
    """

    def __init__(
        self,
        cfg,
        *,
        n_steps: int,
        Ts: float,
        gain: float,
        num_envs: int,
        draws: Draws,
        dtype: torch.dtype = torch.float32,
    ):
        super().__init__()
        self.kinds = nn.ModuleList(
            DISTURBANCES[k].impl(
                getattr(cfg, k), name=k, n_steps=n_steps, Ts=Ts, num_envs=num_envs, draws=draws
            )
            for k in cfg.kinds
        )
        self.gain = float(gain)
        self.register_buffer("table", torch.zeros(num_envs, int(n_steps) + 1, dtype=dtype))
        self.register_buffer("zeros", torch.zeros(num_envs, dtype=dtype))

    @property
    def active(self) -> bool:
        """Whether any kind is configured (else the load is 0 and nothing is drawn)."""
        return len(self.kinds) > 0

    def reset(self, mask: torch.Tensor) -> None:
        """Draw the load of the masked episodes ([B] bool) over their new episode."""
        if not self.active:
            return
        total = self.kinds[0].table()
        for kind in self.kinds[1:]:
            total = total + kind.table()
        new = (total / self.gain).to(self.table.dtype)
        self.table = torch.where(mask.unsqueeze(-1), new, self.table)

    def at(self, k: torch.Tensor) -> torch.Tensor:
        """The load (input units) acting with the input of step ``k`` ([B] int64), ``[B]``."""
        if not self.active:
            return self.zeros
        col = k.clamp(max=self.table.shape[1] - 1).unsqueeze(-1)
        return self.table.gather(1, col).squeeze(-1)
