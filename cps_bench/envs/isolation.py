"""Which channel an alarm comes from: the sensor or the actuator (``detector.response=isolate``).

The detector's trusted observer stops at an alarm; a *shadow* observer goes on trusting the
measurement, ``x̃_k = p̃_k + L (y_meas_k - p̃_k)``, ``p̃_k = a x̃_{k-1} + b sat(u_{k-1})``, and its
normalised innovation ``z̃_k`` is what the two hypotheses are tested on:

* **sensor**: the measurement jumps away from the plant; the shadow observer absorbs the
  jump within a few steps (its innovation decays by ``a (1 - L)`` a step, 0.475 on the
  default plant) and then sees nothing: a bias on the sensor is a step the plant's model
  cannot follow;
* **actuator**: the plant itself moves as with another input; the innovation of the shadow
  observer stays (``b β / (1 - a (1 - L))`` for an input bias ``β``).

Decision: over the alarm's first ``isolate_steps`` steps, the mean of ``z̃`` over the second
half (the first half lets a sensor jump decay); ``|mean| > isolate_level`` and above
:data:`LASTING` times the largest ``|z̃|`` of the first half (what is left of a jump is a small
part of it, ``0.475^5 = 0.024`` on the default plant) accepts *actuator*, else *sensor*. Until then the hypothesis is undecided. A slow sensor drift
(a persistent innovation as well) and a white input noise (an innovation of mean zero) are
the cases this test gets wrong by construction: one output does not tell them apart.
"""

from __future__ import annotations

import torch

UNDECIDED, SENSOR, ACTUATOR = 0, 1, 2
LASTING = 0.25  # an innovation that lasts: the late mean above this share of the early peak
HYPOTHESES = ("undecided", "sensor", "actuator")
"""``("detector", "hypothesis")`` values, by index."""


def isolation_state(num_envs: int, dtype=torch.float32) -> dict[str, torch.Tensor]:
    """A fresh state for :func:`isolate_step`."""
    return {
        "n": torch.zeros(num_envs, dtype=torch.int64),  # steps since the alarm's onset
        "acc": torch.zeros(num_envs, dtype=dtype),  # sum of z̃ over the decision half
        "peak": torch.zeros(num_envs, dtype=dtype),  # largest |z̃| of the first half
        "hyp": torch.zeros(num_envs, dtype=torch.int64),
        "was": torch.zeros(num_envs, dtype=torch.bool),  # the alarm at the previous step
    }


def isolate_step(
    st: dict[str, torch.Tensor], z_shadow: torch.Tensor, alarm: torch.Tensor, *, steps: int,
    level: float,
) -> torch.Tensor:  # fmt: skip
    """Advance the decision by one step; return the hypothesis ``[B]`` (``st`` updated).

    ``z_shadow`` is the shadow observer's normalised innovation, ``alarm`` the detector's
    alarm after this step.

    Examples:
        >>> st = isolation_state(2)
        >>> alarm = torch.tensor([True, True])
        >>> for k in range(4):  # a spike then nothing (sensor) / a lasting residual (actuator)
        ...     z = torch.tensor([5.0 if k == 0 else 0.1, 1.5])
        ...     hyp = isolate_step(st, z, alarm, steps=4, level=0.8)
        >>> [HYPOTHESES[int(h)] for h in hyp]
        ['sensor', 'actuator']
    """
    onset = alarm & ~st["was"]
    n = torch.where(onset, 0, st["n"])
    acc = torch.where(onset, 0.0, st["acc"])
    peak = torch.where(onset, 0.0, st["peak"])
    hyp = torch.where(onset | ~alarm, UNDECIDED, st["hyp"])
    open_ = alarm & (hyp == UNDECIDED)
    n = torch.where(open_, n + 1, n)
    skip = steps // 2
    z = z_shadow.to(acc.dtype)
    acc = torch.where(open_ & (n > skip), acc + z, acc)
    peak = torch.where(open_ & (n <= skip), torch.maximum(peak, z.abs()), peak)
    late = (acc / max(steps - skip, 1)).abs()
    lasting = (late > level) & (late > LASTING * peak)
    decide = open_ & (n >= steps)
    hyp = torch.where(decide, torch.where(lasting, ACTUATOR, SENSOR), hyp)
    st.update(n=n, acc=acc, peak=peak, hyp=hyp, was=alarm.clone())
    return hyp
