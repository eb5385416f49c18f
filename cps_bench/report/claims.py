"""The paper's claims, tested on a sweep: holds / does not hold / undecided.

Each claim of the paper's abstract and conclusions is turned into *checks*. A check is a
statistic computed per seed from paired jobs (same seed, so the same evaluation draws), its
mean over seeds and the 95 % percentile-bootstrap CI of that mean, and the sign the claim
predicts. A check **holds** when the CI excludes 0 on the predicted side, **fails** when it
excludes 0 on the other side, and is **undecided** otherwise (or with fewer than two seeds).
Checks form the *parts* of a claim, combined either way:

* ``all`` (every check must hold): fails if any check fails, holds if every check holds,
  undecided otherwise;
* ``any`` (one check suffices): holds if any check holds, fails if none holds and one
  fails, undecided otherwise.

A claim holds when all its parts hold, does not hold when one fails, else is undecided.

The claims are the paper's claims about its four rewards (:data:`PAPER_REWARDS`). A claim
that names rewards is evaluated only when the sweep has them (claim 1: ``lya`` and another
of the four; claim 2: ``exp`` and another; claim 3: all four), else its verdict is
``not tested (rewards missing)``; claims 4-6 pool over the four that the sweep has (not
tested without any). A reward outside the four (one registered by an extension) is never
pooled into a claim, so it cannot alter a verdict; ``claims.md`` names it as left out.

Resilience is the absolute ``rei`` of the ``all`` row (in-distribution scenarios) and, when
the sweep has it, of the ``all_heldout`` row (both must agree). Pooled statistics average,
per seed, the paired differences over the (controller, algo) groups (or (algo, reward)
pairs) that have every configuration involved.

The claims (paper wording shortened):

1. ``lya`` gives the highest resilience: ``rei(lya) - rei(r) > 0`` for every other reward.
2. ``exp`` is a good trade-off between error and resilience: against every other reward
   ``exp`` is better on ``all.mse`` or on ``rei`` (not dominated).
3. ``pro`` and ``lin`` converge faster but are less robust: frames to 90 % of the final
   training return and ``rei``, ``{pro, lin}`` minus ``{exp, lya}``, both < 0.
4. RL-MPC is more resilient than RL-PID: ``rei(mpc/a/r) - rei(pid/a/r) > 0``.
5. RL-PID trains faster than RL-MPC, in samples: frames until the training return covers 90 %
   of its rise, RL-PID minus RL-MPC, < 0 (deterministic). The cost per frame is not a
   verdict here: a sweep's jobs run beside each other on a shared machine, so their times
   move with the load (two runs of one study gave opposite verdicts); it is measured side
   by side in ``benchmarks/train_cost.py``.
6. PPO's KPIs vary less across seeds than DDPG's: mean over (controller, reward) and over
   ``all.mse``, ``all.rei`` of ``log(std_seeds(ppo) / std_seeds(ddpg)) < 0``, the CI from
   resampling the seeds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cps_bench.records import atomic
from cps_bench.report.paired import by_seed, sign_verdict
from cps_bench.report.stats import BOOT_SEED, CI_LEVEL, N_BOOT, bootstrap_ci, sig3

RETURN_CURVE = "train/episode_return"
CONVERGED_FRACTION = 0.9
"""Convergence: the first frame at which the return has covered 90 % of its way from the first
point to its final level (mean of the last 10 % of the points)."""
NOT_TESTED = "not tested (rewards missing)"
VERDICTS = ("holds", "does not hold", "undecided", NOT_TESTED)
PAPER_REWARDS = ("exp", "pro", "lya", "lin")
"""The rewards the paper's claims are about (claims 1-3 name them; 4-6 pool over them)."""


@dataclass(frozen=True)
class Check:
    """One statistic of a claim: mean over seeds, CI, the predicted sign and its outcome."""

    name: str
    expect: int  # +1: the claim predicts > 0, -1: < 0
    mean: float
    lo: float
    hi: float
    n: int

    @property
    def outcome(self) -> str:
        """``holds`` / ``fails`` / ``undecided``."""
        s = sign_verdict(self.lo, self.hi, self.n)
        return "undecided" if s == 0 else "holds" if s == self.expect else "fails"


def combine(outcomes: Sequence[str], how: str = "all") -> str:
    """Combine ``holds`` / ``fails`` / ``undecided`` outcomes (see the module docstring)."""
    if not outcomes:
        return "undecided"
    if how == "any":
        if "holds" in outcomes:
            return "holds"
        return "fails" if "fails" in outcomes else "undecided"
    if "fails" in outcomes:
        return "fails"
    return "holds" if all(o == "holds" for o in outcomes) else "undecided"


@dataclass(frozen=True)
class Part:
    """Tests of one part of a claim, combined with ``how`` (``all`` or ``any``)."""

    tests: tuple[Check, ...]
    how: str = "all"

    @property
    def outcome(self) -> str:
        return combine([t.outcome for t in self.tests], self.how)


@dataclass(frozen=True)
class Claim:
    """One claim of the paper and the verdict of the sweep: every part must hold."""

    number: int
    text: str
    statistic: str
    parts: tuple[Part, ...] = field(default_factory=tuple)
    missing: tuple[str, ...] = ()  # rewards the claim needs and the sweep lacks: not tested

    @property
    def tests(self) -> tuple[Check, ...]:
        return tuple(t for p in self.parts for t in p.tests)

    @property
    def verdict(self) -> str:
        """``holds`` / ``does not hold`` / ``undecided`` / :data:`NOT_TESTED`."""
        if self.missing:
            return NOT_TESTED
        out = combine([p.outcome for p in self.parts], "all")
        return "does not hold" if out == "fails" else out


# --------------------------------------------------------------------------- per-seed data


def _index(configs: Sequence) -> dict[tuple[str, str, str], object]:
    return {(c.controller, c.algo, c.reward): c for c in configs if c.trained}


def converge_frames(frames: np.ndarray, values: np.ndarray) -> float:
    """Frames until the curve first covers :data:`CONVERGED_FRACTION` of its rise (or fall)."""
    f, v = np.asarray(frames, float), np.asarray(values, float)
    if f.size == 0:
        return math.nan
    final = float(v[-max(1, v.size // 10) :].mean())
    target = v[0] + CONVERGED_FRACTION * (final - v[0])
    reached = v >= target if final >= v[0] else v <= target
    return float(f[int(np.argmax(reached))])


def _converge_by_seed(config) -> dict[int, float]:
    out: dict[int, float] = {}
    for job in config.jobs:
        curve = getattr(job, "curves", {}).get(RETURN_CURVE)
        if curve is not None and job.seed not in out:
            x = converge_frames(*curve)
            if math.isfinite(x):
                out[job.seed] = x
    return out


Getter = Callable[[object], Mapping[int, float]]


def _kpi(scenario: str, key: str) -> Getter:
    return lambda c: by_seed(c, scenario, key)


def _pooled(
    configs: Sequence,
    groups: Sequence[tuple[Sequence[tuple], Sequence[tuple]]],
    get: Getter,
    name: str,
    expect: int,
    n_boot: int,
    seed: int,
) -> Check:
    """Per seed: mean over groups of ``mean(get(A)) - mean(get(B))``; then mean and CI.

    Each group is ``(A keys, B keys)`` of ``(controller, algo, reward)``; a group counts for a
    seed only if every configuration in it has that seed.
    """
    idx = _index(configs)
    per_seed: dict[int, list[float]] = {}
    for keys_a, keys_b in groups:
        if not all(k in idx for k in (*keys_a, *keys_b)):
            continue
        va = [get(idx[k]) for k in keys_a]
        vb = [get(idx[k]) for k in keys_b]
        common = set.intersection(*(set(v) for v in (*va, *vb)))
        for s in common:
            d = np.mean([v[s] for v in va]) - np.mean([v[s] for v in vb])
            per_seed.setdefault(s, []).append(float(d))
    values = [float(np.mean(v)) for _, v in sorted(per_seed.items())]
    mean, lo, hi = bootstrap_ci(values, n_boot, seed=seed)
    return Check(name, expect, mean, lo, hi, len(values))


def _pairs(configs: Sequence) -> tuple[list[str], list[str], list[str]]:
    """Controllers, algorithms and the paper's rewards (:data:`PAPER_REWARDS`) of the
    trained configurations, in the sweep's order."""
    trained = [c for c in configs if c.trained]
    ctrls = list(dict.fromkeys(c.controller for c in trained))
    algos = list(dict.fromkeys(c.algo for c in trained))
    rewards = [r for r in dict.fromkeys(c.reward for c in trained) if r in PAPER_REWARDS]
    return ctrls, algos, rewards


def other_rewards(configs: Sequence) -> list[str]:
    """The trained rewards of the sweep outside :data:`PAPER_REWARDS` (no claim pools them)."""
    trained = dict.fromkeys(c.reward for c in configs if c.trained)
    return [r for r in trained if r not in PAPER_REWARDS]


def _missing(
    configs: Sequence, rewards: Sequence[str], need: Sequence[str], one_of: Sequence[str] = ()
) -> tuple:
    """The rewards a trained sweep lacks for a claim: each of ``need``, and one of ``one_of``
    (then all of them are listed). A sweep of baselines only lacks none (it is undecided)."""
    if not any(c.trained for c in configs):
        return ()
    out = [r for r in need if r not in rewards]
    if one_of and not any(r in rewards for r in one_of):
        out += list(one_of)
    return tuple(out)


def _resilience(configs: Sequence) -> list[tuple[str, Getter]]:
    """``rei`` of ``all`` and, when present in the sweep, of ``all_heldout``."""
    out = [("all.rei", _kpi("all", "rei"))]
    if any("all_heldout" in j.kpis for c in configs for j in c.jobs):
        out.append(("all_heldout.rei", _kpi("all_heldout", "rei")))
    return out


# --------------------------------------------------------------------------- the claims


def _single(tests: Sequence[Check]) -> tuple[Part, ...]:
    return tuple(Part((t,)) for t in tests)


def claim_lya(configs: Sequence, n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> Claim:
    ctrls, algos, rewards = _pairs(configs)
    tests = [
        _pooled(
            configs,
            [([(c, a, "lya")], [(c, a, r)]) for c in ctrls for a in algos],
            get,
            f"{name}: lya − {r}",
            +1,
            n_boot,
            seed,
        )
        for name, get in _resilience(configs)
        for r in rewards
        if r != "lya"
    ]
    return Claim(
        1,
        "`lya` gives the highest resilience",
        "ReI of `lya` minus ReI of each other reward (same controller, algorithm and seed); "
        "every difference must be > 0",
        _single(tests),
        _missing(configs, rewards, ["lya"], [r for r in PAPER_REWARDS if r != "lya"]),
    )


def claim_exp(configs: Sequence, n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> Claim:
    ctrls, algos, rewards = _pairs(configs)
    metrics = [("all.mse", _kpi("all", "mse"), -1), ("all.rei", _kpi("all", "rei"), +1)]
    parts = []
    for r in (r for r in rewards if r != "exp"):
        groups = [([(c, a, "exp")], [(c, a, r)]) for c in ctrls for a in algos]
        tests = tuple(
            _pooled(configs, groups, get, f"{name}: exp − {r}", sign, n_boot, seed)
            for name, get, sign in metrics
        )
        parts.append(Part(tests, "any"))
    return Claim(
        2,
        "`exp` is a good trade-off between error and resilience",
        "against each other reward, `exp` is better on all.mse (< 0) or on all.rei (> 0), same "
        "controller, algorithm and seed: not dominated by any reward",
        tuple(parts),
        _missing(configs, rewards, ["exp"], [r for r in PAPER_REWARDS if r != "exp"]),
    )


def claim_pro_lin(configs: Sequence, n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> Claim:
    ctrls, algos, rewards = _pairs(configs)
    groups = [
        ([(c, a, "pro"), (c, a, "lin")], [(c, a, "exp"), (c, a, "lya")])
        for c in ctrls
        for a in algos
    ]
    what = "{pro,lin} − {exp,lya}"
    tests = [_pooled(configs, groups, _converge_by_seed, f"frames: {what}", -1, n_boot, seed)]
    tests += [
        _pooled(configs, groups, get, f"{name}: {what}", -1, n_boot, seed)
        for name, get in _resilience(configs)
    ]
    return Claim(
        3,
        "`pro` and `lin` converge faster but are less robust",
        "mean of `pro`, `lin` minus mean of `exp`, `lya` (same controller, algorithm and seed) "
        f"of the frames until the training return covers {CONVERGED_FRACTION:.0%} of its rise "
        "(< 0) and of ReI (< 0)",
        _single(tests),
        _missing(configs, rewards, ["pro", "lin", "exp", "lya"]),
    )


def claim_mpc_resilient(configs: Sequence, n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> Claim:
    _, algos, rewards = _pairs(configs)
    groups = [([("mpc", a, r)], [("pid", a, r)]) for a in algos for r in rewards]
    tests = [
        _pooled(configs, groups, get, f"{name}: RL-MPC − RL-PID", +1, n_boot, seed)
        for name, get in _resilience(configs)
    ]
    return Claim(
        4,
        "RL-MPC is more resilient than RL-PID",
        "ReI of RL-MPC minus ReI of RL-PID, same algorithm, reward and seed (> 0)",
        _single(tests),
        _missing(configs, rewards, [], PAPER_REWARDS),
    )


def claim_pid_faster(configs: Sequence, n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> Claim:
    _, algos, rewards = _pairs(configs)
    groups = [([("pid", a, r)], [("mpc", a, r)]) for a in algos for r in rewards]
    name = "frames to converge: RL-PID − RL-MPC"
    test = _pooled(configs, groups, _converge_by_seed, name, -1, n_boot, seed)
    return Claim(
        5,
        "RL-PID trains faster than RL-MPC (sample efficiency)",
        f"frames until the training return covers {CONVERGED_FRACTION:.0%} of its rise, RL-PID "
        "minus RL-MPC, same algorithm, reward and seed (< 0). Deterministic: no verdict of "
        "this report rests on the wall or CPU time of jobs that ran beside other work; the "
        "cost per frame is measured side by side, interleaved, in `benchmarks/train_cost.py` "
        "(docs/benchmarks.md)",
        _single([test]),
        _missing(configs, rewards, [], PAPER_REWARDS),
    )


def _spread_ratio(ppo: np.ndarray, ddpg: np.ndarray, cols: np.ndarray) -> float:
    sp, sd = ppo[:, cols].std(axis=1, ddof=1), ddpg[:, cols].std(axis=1, ddof=1)
    return float(np.mean(np.log((sp + 1e-12) / (sd + 1e-12))))


def claim_ppo_stable(configs: Sequence, n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> Claim:
    """Spread across seeds: its own bootstrap, resampling the seeds jointly for every pair."""
    ctrls, _, rewards = _pairs(configs)
    idx = _index(configs)
    pairs = [
        (by_seed(idx[(c, "ppo", r)], *m), by_seed(idx[(c, "ddpg", r)], *m))
        for c in ctrls
        for r in rewards
        for m in (("all", "mse"), ("all", "rei"))
        if (c, "ppo", r) in idx and (c, "ddpg", r) in idx
    ]
    seeds = sorted(set.intersection(*(set(p) & set(d) for p, d in pairs))) if pairs else []
    n = len(seeds)
    mean = lo = hi = math.nan
    if n >= 2:
        ppo = np.array([[p[s] for s in seeds] for p, _ in pairs])  # [pairs, seeds]
        ddpg = np.array([[d[s] for s in seeds] for _, d in pairs])
        rng = np.random.default_rng(seed)
        boot = [_spread_ratio(ppo, ddpg, rng.integers(0, n, n)) for _ in range(n_boot)]
        q = 100.0 * (1.0 - CI_LEVEL) / 2.0
        lo, hi = (float(x) for x in np.percentile(boot, [q, 100.0 - q]))
        mean = _spread_ratio(ppo, ddpg, np.arange(n))
    test = Check("log(std PPO / std DDPG) of all.mse, all.rei", -1, mean, lo, hi, n)
    return Claim(
        6,
        "PPO's KPIs vary less across seeds than DDPG's",
        "log of the std over seeds of PPO over that of DDPG, mean over controller, reward and "
        "KPI (all.mse, all.rei), < 0; CI by resampling the seeds",
        (Part((test,)),),
        _missing(configs, rewards, [], PAPER_REWARDS),
    )


CLAIMS = (
    claim_lya,
    claim_exp,
    claim_pro_lin,
    claim_mpc_resilient,
    claim_pid_faster,
    claim_ppo_stable,
)


def evaluate_claims(configs: Sequence, n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> list[Claim]:
    """Every claim of :data:`CLAIMS` on the sweep's configurations."""
    return [f(configs, n_boot, seed) for f in CLAIMS]


# --------------------------------------------------------------------------- claims.md


def _num(x: float) -> str:
    return sig3(x, sign=True)


def claims_md(
    claims: Sequence[Claim], n_boot: int = N_BOOT, others: Sequence[str] = ()
) -> list[str]:
    """The claims section: one line per claim, then the checks behind each verdict.

    ``others``: the sweep's rewards outside :data:`PAPER_REWARDS` (:func:`other_rewards`),
    named as left out of the claims.
    """
    lines = [
        "## The paper's claims, tested",
        "",
        f"Each statistic is a per-seed paired difference (same seed, same evaluation draws); "
        f"mean over seeds and {CI_LEVEL:.0%} percentile-bootstrap CI ({n_boot} resamples). A "
        "check holds when its CI excludes 0 on the side the claim predicts, fails when it "
        "excludes 0 on the other side; a claim holds when every part holds, does not hold when "
        "a part fails, and is undecided otherwise.",
        "",
        "| # | claim | verdict | check (outcome) | mean [CI] | seeds |",
        "|---|---|---|---|---|---|",
    ]
    for c in claims:
        if c.missing:
            need = ", ".join(f"`{r}`" for r in c.missing)
            lines.append(f"| {c.number} | {c.text} | **{c.verdict}** | needs {need} | | 0 |")
            continue
        for i, t in enumerate(c.tests or (Check("no data", 0, math.nan, math.nan, math.nan, 0),)):
            head = [str(c.number), c.text, f"**{c.verdict}**"] if i == 0 else ["", "", ""]
            ci = f"{_num(t.mean)} [{_num(t.lo)}, {_num(t.hi)}]"
            lines.append(f"| {' | '.join(head)} | {t.name} ({t.outcome}) | {ci} | {t.n} |")
    if others:
        names = ", ".join(f"`{r}`" for r in others)
        lines += [
            "",
            f"Rewards outside the paper's four ({', '.join(PAPER_REWARDS)}) are not part of "
            f"these claims: {names} (their configurations are in the tables of the report).",
        ]
    lines += ["", "How each claim is tested:", ""]
    lines += [f"{c.number}. {c.text}: {c.statistic}." for c in claims]
    lines.append("")
    return lines


def write_claims_md(
    path: Path,
    claims: Sequence[Claim],
    n_boot: int = N_BOOT,
    canary: str = "",
    others: Sequence[str] = (),
) -> Path:
    """``claims.md`` of the report; ``canary``: the clock canary's verdict line, first;
    ``others``: the rewards left out of the claims (:func:`claims_md`)."""
    counts = {v: sum(c.verdict == v for c in claims) for v in VERDICTS}
    if not counts[NOT_TESTED]:
        del counts[NOT_TESTED]
    head = ["# The paper's claims on this sweep", ""]
    if canary:
        head += [canary, ""]
    head.append(", ".join(f"{n} {v}" for v, n in counts.items()) + ".")
    atomic.write_text(path, "\n".join([*head, "", *claims_md(claims, n_boot, others)]))
    return path
