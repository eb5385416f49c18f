"""One random stream per component: adding an attack type or a disturbance moves no other
component's draws (asserted on the draws themselves)."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest
import torch

from cps_bench.config.base import AttackParams
from cps_bench.config.registry import ATTACKS, DISTURBANCES
from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.attacks import AttackEffect
from cps_bench.envs.disturbances import DisturbanceKind
from cps_bench.envs.draws import Draws, stream_of
from tests.registered import unregister


class RecordingDraws(Draws):
    """Draws that keep every number they hand out, by stream, in call order."""

    def __init__(self, seed: int):
        super().__init__(seed)
        self.log: dict[str, list[torch.Tensor]] = {}

    def _keep(self, name, x):
        self.log.setdefault(stream_of(name), []).append(x.clone())
        return x

    def uniform(self, name, shape):
        return self._keep(name, super().uniform(name, shape))

    def normal(self, name, shape):
        return self._keep(name, super().normal(name, shape))

    def integers(self, name, high, shape):
        return self._keep(name, super().integers(name, high, shape))


@dataclass
class ToyParams(AttackParams):
    toy_rate: float = 0.05
    toy_rate_range: list[float] = field(default_factory=lambda: [0.01, 0.1])


class ToyRamp(AttackEffect):
    """A ramp with a magnitude drawn at every reset and a random jitter every step."""

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self.register_buffer("rate", torch.full((ctx.num_envs,), params.toy_rate))

    def draw(self, reset):
        self.rate = self.uniform("rate", self.params.toy_rate_range).float()

    def apply(self, out, *, value, k, k_a, k_b, window, at_start):
        jitter = self.draws.normal(self.draw_name("jitter"), (self.ctx.num_envs,))
        return torch.where(window, out + self.rate * (k - k_a) + 0.01 * jitter, out)


@dataclass
class GustParams:
    size: float = 0.2


class Gust(DisturbanceKind):
    def table(self):
        u = self.uniform("at", (self.num_envs, self.n_steps + 1))
        return self.params.size * (u < 0.01).double()


@pytest.fixture
def toys():
    ATTACKS.register("toyramp", schema=ToyParams, impl=ToyRamp, order=90)
    DISTURBANCES.register("gust", schema=GustParams, impl=Gust, order=90)
    try:
        yield
    finally:
        unregister(ATTACKS, "toyramp")
        unregister(DISTURBANCES, "gust")


def _draws(overrides, attacks, steps=120, B=8):
    cfg = load(["controller=pid", "attack.magnitudes=random", *overrides])
    draws = RecordingDraws(3)
    env = make_env(cfg, B, attacks=attacks, draws=draws)
    td = env.reset()
    zeros = torch.zeros(env.action_spec.shape)
    for _ in range(steps):  # into the next episode: a second reset on the way
        _, td = env.step_and_maybe_reset(td.set("action", zeros))
    env.reset()
    return draws.log


def _same(a, b, streams):
    for s in streams:
        assert len(a[s]) == len(b[s]), s
        assert all(torch.equal(x, y) for x, y in zip(a[s], b[s])), s


MIX = ["none", "drift", "noise", "dos", "fdi"]
SHORT = ["episode.steps=50", "eval.heldout=[]"]


def test_streams_of_one_seed_are_independent():
    a = Draws(0)
    first = a.uniform("plant.xi", (4,))
    b = Draws(0)
    b.normal("channel.noise", (100,))
    b.uniform("attack.fdi.bias", (7,))
    assert torch.equal(b.uniform("plant.xi", (4,)), first)
    assert not torch.equal(Draws(1).uniform("plant.xi", (4,)), first)
    with pytest.raises(ValueError, match="<stream>.<what>"):
        a.uniform("nodot", (1,))


def test_a_new_attack_type_moves_no_other_components_draws(toys):
    before = _draws(SHORT, MIX)
    registered = _draws(SHORT, MIX)  # registered, not in the mix: every draw as before
    assert registered.keys() == before.keys()
    _same(registered, before, before)
    mixed = _draws(SHORT, [*MIX, "toyramp"])
    assert "attack.toyramp" in mixed and "attack.toyramp" not in before
    others = [s for s in before if s != "attack"]  # "attack": the pick from the mix itself
    assert {"plant", "channel", "timing", "reference", "attack.noise", "attack.fdi"} <= set(others)
    _same(mixed, before, others)
    assert not all(torch.equal(x, y) for x, y in zip(mixed["attack"], before["attack"]))


def test_a_new_disturbance_moves_no_other_components_draws(toys):
    before = _draws(SHORT, MIX)
    gusty = _draws([*SHORT, "disturbance.kinds=[step,walk,gust]"], MIX)
    assert "disturbance.gust" in gusty and "disturbance.gust" not in before
    _same(gusty, before, before)  # every stream there before: bit for bit
    calm = _draws([*SHORT, "disturbance=none"], MIX)
    assert "disturbance.step" not in calm
    _same(calm, before, [s for s in before if not s.startswith("disturbance.")])
