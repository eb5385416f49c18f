"""Plain scalar Python reference of the plant, channel and attacks (docs/model.md), one episode at a time.

It shares no code with ``cps_bench.envs``: lists and floats only. The random numbers
come from a :class:`ScriptedDraws`, which the batched env consumes too.
"""

from __future__ import annotations

import math

import torch

from cps_bench.envs.draws import Draws

ORACLE_TYPES = ["none", "drift", "noise", "dos", "fdi", "replay"]
"""The attack types the oracle implements (the attacks that know the defender, ``stealthy``
and ``covert``, are checked by hand in tests/envs/test_stealthy.py)."""


class ScriptedDraws(Draws):
    """Pre-generated random numbers per named stream, handed out in call order.

    ``streams[name]`` is a tensor ``[n_calls, B]``; the i-th call for ``name`` gets row i.
    """

    def __init__(self, streams: dict[str, torch.Tensor], *, dtype=torch.float64):
        super().__init__(0, dtype=dtype)
        self.streams = streams
        self.calls: dict[str, int] = {}

    def _next(self, name, shape):
        i = self.calls.get(name, 0)
        self.calls[name] = i + 1
        return self.streams[name][i].reshape(shape)

    def uniform(self, name, shape):
        return self._next(name, shape).to(self.dtype)

    def normal(self, name, shape):
        return self._next(name, shape).to(self.dtype)

    def integers(self, name, high, shape):
        v = self._next(name, shape).to(torch.int64)
        assert int(v.max()) < high
        return v


def make_streams(
    n_calls: int,
    B: int,
    *,
    max_delay: int,
    n_types: int,
    seed: int = 0,
    n_steps: int = 300,
    ref_changes: int = 3,
    plant_dims: int = 0,
):
    """Scripted draws of every stream, ``[n_calls, B, ...]`` (the shape of one call per row);
    ``plant_dims`` > 0: ``plant.xi`` of ``[n_calls, B, plant_dims]`` (a plant drawing several
    parameters per episode)."""
    g = torch.Generator().manual_seed(seed)
    f64 = torch.float64

    def rand(*shape):
        return torch.rand(n_calls, B, *shape, generator=g, dtype=f64)

    N = n_steps
    return {
        "plant.xi": rand(plant_dims) if plant_dims else rand(),
        "plant.phase": rand(),
        "channel.noise": torch.randn(n_calls, B, generator=g, dtype=f64),
        "channel.drop": rand(),
        "channel.delay": torch.randint(0, max_delay + 1, (n_calls, B), generator=g),
        "attack.noise.n": torch.randn(n_calls, B, generator=g, dtype=f64),
        "attack.type": torch.randint(0, n_types, (n_calls, B), generator=g),
        "timing.onset": rand(),
        "timing.duration": rand(),
        "attack.drift.rate": rand(),
        "attack.noise.gain": rand(),
        "attack.fdi.bias": rand(),
        "attack.fdi.sign": rand(),
        "reference.levels": rand(ref_changes + 1),
        "reference.times": rand(ref_changes),
        "disturbance.step.arrive": rand(N),
        "disturbance.step.amp": rand(N),
        "disturbance.step.sign": rand(N),
        "disturbance.walk.xi": torch.randn(n_calls, B, N, generator=g, dtype=f64),
    }


def oracle_window(cfg, streams, b: int) -> tuple[int, int]:
    """Episode ``b``'s attack window ``[k_a, k_b)`` (its own draws with timing=random)."""
    at, N = cfg.attack, cfg.episode.steps
    if at.timing == "fixed":
        return round(at.start * N), round(at.end * N)
    onset = at.onset_min + (at.onset_max - at.onset_min) * float(streams["timing.onset"][0, b])
    dur = at.duration_min + (at.duration_max - at.duration_min) * float(
        streams["timing.duration"][0, b]
    )
    k_a = round(onset * N)
    return k_a, min(N, max(k_a + 1, round((onset + dur) * N)))


def oracle_reference(cfg, streams, b: int) -> list[float]:
    """Episode ``b``'s reference ``r_k``, ``k = 0 .. N`` (docs/model.md, Episode), by hand."""
    ep, N = cfg.episode, cfg.episode.steps
    if ep.reference == "paper":
        out = []
        for k in range(N + 1):
            t = k * cfg.plant.Ts
            i = max(j for j, t0 in enumerate(ep.ref_times) if t0 <= t + 1e-9)
            out.append(float(ep.ref_values[i]))
        return out
    lo, hi = cfg.plant.r_range
    levels = [lo + (hi - lo) * float(v) for v in streams["reference.levels"][0, b]]
    at = [1 + int(float(v) * (N - 1)) for v in streams["reference.times"][0, b]]
    return [levels[sum(1 for a in at if a <= k)] for k in range(N + 1)]


def oracle_load(cfg, streams, b: int, gain: float) -> list[float]:
    """Episode ``b``'s load at the input ``d_k``, ``k = 0 .. N`` (input units), by hand."""
    N, Ts, dist = cfg.episode.steps, cfg.plant.Ts, cfg.disturbance
    total = [0.0] * (N + 1)
    if "step" in dist.kinds:
        p = dist.step
        prob = 1.0 - math.exp(-p.rate * Ts)
        level = 0.0
        for k in range(N):
            if float(streams["disturbance.step.arrive"][0, b, k]) < prob:
                a = p.amp_min + (p.amp_max - p.amp_min) * float(
                    streams["disturbance.step.amp"][0, b, k]
                )
                level = -a if float(streams["disturbance.step.sign"][0, b, k]) < 0.5 else a
            total[k] += level
        total[N] += level
    if "walk" in dist.kinds:
        p = dist.walk
        phi = math.exp(-Ts / p.tau)
        c = p.sigma * math.sqrt(1.0 - phi * phi)
        w = 0.0
        for k in range(N):
            total[k] += w
            w = phi * w + c * float(streams["disturbance.walk.xi"][0, b, k])
        total[N] += w
    return [v / gain for v in total]


def oracle_magnitudes(cfg, streams, b: int) -> tuple[float, float, float]:
    """Episode ``b``'s ``(rate, gain, bias)``: nominal, or drawn from the ranges."""
    at = cfg.attack
    if at.magnitudes == "nominal":
        return at.rate, at.gain, at.bias

    def u(name, lo_hi):
        return lo_hi[0] + (lo_hi[1] - lo_hi[0]) * float(streams[f"attack.{name}"][0, b])

    bias = u("fdi.bias", at.bias_range)
    if float(streams["attack.fdi.sign"][0, b]) < 0.5:
        bias = -bias
    return u("drift.rate", at.rate_range), u("noise.gain", at.gain_range), bias


def oracle_episode(cfg, streams, b: int, u_cmd: list[float], types: list[str]) -> dict:
    """Simulate episode ``b`` of the batch with plant inputs ``u_cmd`` (one per step).

    Returns per-step lists ``y`` (true), ``y_meas``, ``u`` (applied), ``d`` (the load that
    acted with it), ``tau``, ``active`` for k = 0..len(u_cmd) (``u``/``d``/``tau`` for
    k < len(u_cmd)) and the reference ``r`` for k = 0..N.
    """
    p, ch, at = cfg.plant, cfg.channel, cfg.attack
    N = cfg.episode.steps
    n = len(u_cmd)
    k_a, k_b = oracle_window(cfg, streams, b)
    rate, gain, bias = oracle_magnitudes(cfg, streams, b)
    k_drift = round(ch.drift_start * N)
    kind = types[int(streams["attack.type"][0, b])] if len(types) > 1 else types[0]
    if p.tau_schedule == "sinusoid":
        phase = 2 * math.pi * float(streams["plant.phase"][0, b])

        def tau_at(k):
            return p.tau_mean + p.tau_std * math.sin(2 * math.pi * k * p.Ts / p.tau_period + phase)
    else:
        tau_ep = p.tau_mean + p.tau_std * (2 * float(streams["plant.xi"][0, b]) - 1)

        def tau_at(k):
            return tau_ep

    x = p.x0
    packets = []  # every packet ever sent: (index, value, arrival, delivered)
    last_val, last_idx = x, -1
    hold = None
    load = oracle_load(cfg, streams, b, p.K)  # the LPV plant's nominal gain is K
    out = {"y": [], "y_meas": [], "u": [], "d": [], "tau": [], "active": [], "kind": kind}
    out["r"] = oracle_reference(cfg, streams, b)
    out["window"] = (k_a, k_b)
    noise_calls = 0
    tape = {}  # replay: the value transmitted at each step

    def attacked(k, v):
        nonlocal hold, noise_calls
        in_win = k_a <= k < k_b
        tape[k] = v
        if k == k_a:
            hold = v
        if kind == "drift" and in_win:
            v = v + rate * (k - k_a) * p.Ts
        if "noise" in types:
            z = float(streams["attack.noise.n"][noise_calls, b])
            noise_calls += 1
            if kind == "noise" and in_win:
                v = v + gain * ch.noise_std * z
        if kind == "dos" and in_win:
            v = hold
        if kind == "fdi" and in_win:
            v = v + bias
        if kind == "replay" and in_win:
            v = tape[max(0, k - (k_b - k_a))]  # the env clamps at step 0 too
        return v

    for k in range(n + 1):
        y = x
        if ch.enabled:
            sent = y + ch.noise_std * float(streams["channel.noise"][k, b])
            ok = float(streams["channel.drop"][k, b]) >= ch.p_drop
            packets.append((k, sent, k + int(streams["channel.delay"][k, b]), ok))
            arrived = [pk for pk in packets if pk[3] and pk[2] <= k and pk[0] > last_idx]
            if arrived:
                best = max(arrived, key=lambda pk: pk[0])
                last_idx, last_val = best[0], best[1]
            ym = last_val + ch.drift_rate * max(0, k - k_drift)
        else:
            ym = y
        if at.target == "sensor":
            ym = attacked(k, ym)
        out["y"].append(y)
        out["y_meas"].append(ym)
        out["active"].append(kind != "none" and k_a <= k < k_b)
        if k == n:
            break
        u = u_cmd[k]
        if at.target == "actuator":
            u = attacked(k, u)
        u = min(max(u, p.u_min), p.u_max)
        tau = tau_at(k)
        out["u"].append(u)
        out["d"].append(load[k])
        out["tau"].append(tau)
        x = (1 - p.Ts / tau) * x + (p.Ts * p.K / tau) * (
            u + load[k] if cfg.disturbance.kinds else u
        )
    return out
