"""The evaluation suite: a controller on every scenario of ``eval.scenarios`` (in-distribution:
the training attacks at their nominal magnitudes) and ``eval.heldout`` (attacks never trained
on, :mod:`cps_bench.config.scenarios`); ``kpis.csv`` has a row per scenario, ``all`` (mean over the
in-distribution scenarios) and ``all_heldout`` (mean over the held-out ones). Every episode
has its own attack window (``attack.timing``), its KPIs are computed on it, and
``trajectories.csv`` carries it (``k_a``, ``k_b``).

Each scenario runs ``eval.episodes`` episodes in one batch with seeds that differ from
the training seeds (``seed + eval.seed_offset``; the same for every scenario and every
controller, so all of them meet the same plants and channel draws), stepped from an
explicit reset to the step ``N`` at which the env truncates; it records what
``env.rollout(N, policy, break_when_any_done=False)`` would, at less cost
(:func:`run_scenario`). Then one more episode at batch size 1 measures the controller's
per-step compute time (``step_time_max_ms``, ``step_time_mean_ms``, ``step_time_p99_ms``).

With a magnitude ladder (``eval.magnitudes``, docs/robustness.md) every scenario whose attack
has a magnitude runs again at each multiple ``m`` of it, with the same seeds (the same
plants, channel and window draws: paired), as the ``kpis.csv`` rows ``<scenario>@<m>x`` after
``all`` / ``all_heldout`` (which they do not enter); their trajectories are not kept.
"""

from __future__ import annotations

import csv
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type

from cps_bench.config.scenarios import get as get_scenario
from cps_bench.config.scenarios import ladder, parse_rung, scenario_config
from cps_bench.config.schema import Config
from cps_bench.controllers.assembly import make_env
from cps_bench.controllers.base import ControllerWrapper, controller_of
from cps_bench.envs.attacks import Attack
from cps_bench.envs.isolation import ACTUATOR, SENSOR
from cps_bench.evaluation import kpi, kpi_detection, traj_summary
from cps_bench.evaluation.detection import ROC_COLUMNS, roc_rows
from cps_bench.records import atomic
from cps_bench.records.csv_table import write_rows

TRAJ_FIELDS = ("r", "y", "y_meas", "u", "d", "tau", "attack")
# the header of eval/kpis.csv: the KPIs and costs, then the detection KPIs
CSV_COLUMNS = (
    "scenario",
    *kpi.KPI_COLUMNS,
    *kpi_detection.DETECTION_KEYS,
    *kpi_detection.ISOLATION_KEYS,
)
DETECTOR_FIELDS = ("alarm", "det_stat")  # trajectories.csv, after the parameters
PARAM_COLUMNS = ("kp", "ki", "kd", "w_y", "w_du")
WINDOW_FIELDS = ("k_a", "k_b")  # trajectories.csv: the episode's attack window [k_a, k_b)

Policy = Callable[[TensorDictBase], TensorDictBase]


@dataclass
class ScenarioResult:
    """Trajectories ``[E, N]`` of one scenario and its KPIs."""

    scenario: str
    # r, y, y_meas, u, d (the load), tau, attack, params [E, N, P], alarm, det_stat
    arrays: dict[str, np.ndarray]
    param_names: tuple[str, ...]
    kpis: dict[str, float]
    fallbacks: int = 0
    detection: dict[str, float] = field(default_factory=kpi_detection.no_detector)
    roc: list[dict] = field(default_factory=list)  # detection KPIs over thresholds


@dataclass
class EvalResult:
    scenarios: list[ScenarioResult]
    step_time_max_ms: float
    Ts: float
    window: tuple[int, int] | None  # the common window [k_a, k_b) (attack.timing=fixed)
    rows: list[dict] = field(default_factory=list)  # the kpis.csv rows, then all, all_heldout
    # the rungs of eval.magnitudes (their KPIs; no trajectories), rows after all_heldout
    rungs: list[ScenarioResult] = field(default_factory=list)

    @property
    def all_row(self) -> dict:
        """The ``all`` row: the mean over the in-distribution scenarios."""
        return next(r for r in self.rows if r["scenario"] == "all")


def _prepare(env, norm_state: dict | None) -> ControllerWrapper:
    ctrl = controller_of(env)
    if norm_state is not None:
        ctrl.norm.load_state_dict(norm_state)
    ctrl.freeze_norm(True)
    return ctrl


def zero_policy(env) -> Policy:
    """The policy of a baseline: the zero action (parameters stay at their start)."""
    zeros = torch.zeros(env.action_spec.shape, dtype=env.action_spec.dtype)

    def policy(td: TensorDictBase) -> TensorDictBase:
        td.set("action", zeros)
        return td

    return policy


@torch.no_grad()
def run_scenario(
    cfg: Config, scenario: str, *, policy: Policy | None, norm_state: dict | None, seed: int
) -> ScenarioResult:
    """Roll out ``cfg.eval.episodes`` episodes of ``scenario``; trajectories and KPIs.

    An explicit step loop, not ``env.rollout(N, policy, break_when_any_done=False)``: it
    records the same fields bit for bit (``tests/evaluation/test_evaluate_rollout.py``), but the
    rollout's ``step_mdp`` on every step and its stack of every key cost 9-18 % more CPU per
    scenario, about 5 % of a baseline run (docs/history.md). Each step records
    the state it starts from (``r, y, y_meas, tau, attack``, the detector's outputs) and
    what it applied (``u``, the parameters in force); the MPC fallbacks are the controller's
    counter before and after.
    """
    E = cfg.eval.episodes
    cfg_sc = scenario_config(cfg, scenario)
    env = make_env(cfg_sc, E, attacks=[cfg_sc.attack.name], seed=seed)
    ctrl = _prepare(env, norm_state)
    act = policy if policy is not None else zero_policy(env)
    fallbacks0 = getattr(ctrl, "fallbacks", 0)
    arrays = rollout_arrays(cfg, env, act)
    fallbacks = int(getattr(ctrl, "fallbacks", 0) - fallbacks0)
    return scenario_result(cfg, scenario, arrays, ctrl.param_names, fallbacks)


def rollout_arrays(cfg: Config, env, act: Policy) -> dict[str, np.ndarray]:
    """The recorded fields of ``cfg.episode.steps`` steps of ``env`` from a reset, ``[B, N, ...]``,
    and each episode's attack window (``k_a``, ``k_b``, ``[B]``); see :func:`run_scenario`."""
    cols: dict[str, list[torch.Tensor]] = {k: [] for k in (*TRAJ_FIELDS, "params")}
    detector = cfg.detector.name != "none"
    if detector:
        cols.update(alarm=[], det_stat=[], det_z=[])
    isolate = detector and cfg.detector.response == "isolate"
    if isolate:
        cols["hypothesis"] = []  # 0 undecided, 1 sensor, 2 actuator (cps_bench.envs.isolation)
    td = env.reset()
    attack = next(t for t in env.transform if isinstance(t, Attack))
    windows = {"k_a": attack.k_a.numpy().copy(), "k_b": attack.k_b.numpy().copy()}
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(cfg.episode.steps):
            td = act(td)
            td = env.step(td)
            nxt = td.get("next")
            cols["r"].append(td.get(("ref", "r")))
            cols["y"].append(td.get(("plant", "y")))
            # the measurement as received (the controller may see the detector's estimate)
            cols["y_meas"].append(td.get(("detector", "y_raw")) if detector else td.get("y_meas"))
            if detector:
                cols["alarm"].append(td.get(("detector", "alarm")))
                cols["det_stat"].append(td.get(("detector", "stat")))
                cols["det_z"].append(td.get(("detector", "z")))
            if isolate:
                cols["hypothesis"].append(td.get(("detector", "hypothesis")))
            cols["tau"].append(td.get(("plant", "tau")))
            cols["attack"].append(td.get(("attack", "active")))
            cols["u"].append(nxt.get(("plant", "u")))
            cols["d"].append(nxt.get(("plant", "d")))  # the load that acted with u
            cols["params"].append(nxt.get(("controller", "params")))
            td = nxt
    arrays = {k: torch.stack(v, dim=1).double().numpy() for k, v in cols.items()}
    arrays.update(windows)  # each episode's own attack window [k_a, k_b), [E]
    return arrays


def scenario_result(
    cfg: Config,
    scenario: str,
    arrays: dict[str, np.ndarray],
    param_names: tuple[str, ...],
    fallbacks: int,
) -> ScenarioResult:
    """KPIs (and detection KPIs) of one scenario's recorded episodes (:func:`rollout_arrays`)."""
    kpis = kpi.episode_kpis(
        arrays["r"],
        arrays["y"],
        arrays["u"],
        Ts=cfg.plant.Ts,
        k_a=arrays["k_a"],
        k_b=arrays["k_b"],
        pre_window=cfg.kpi.pre_window,
        post_delay=cfg.kpi.post_delay,
        e_tol=cfg.kpi.e_tol,
        mam_limits=tuple(cfg.kpi.mam_limits),
    )
    det, roc = kpi_detection.no_detector(), []
    if cfg.detector.name != "none":
        flag = arrays["attack"] > 0
        det = kpi_detection.detection_kpis(arrays["alarm"] > 0, flag, cfg.plant.Ts)
        det.update(dict.fromkeys(kpi_detection.ISOLATION_KEYS, float("nan")))
        if "hypothesis" in arrays and flag.any():
            det.update(
                kpi_detection.isolation_kpis(
                    arrays["hypothesis"], flag, attacked_channel(scenario_config(cfg, scenario))
                )
            )
        roc = roc_rows(cfg, scenario, arrays["det_z"], flag)
    return ScenarioResult(scenario, arrays, param_names, kpis, fallbacks, det, roc)


def attacked_channel(cfg: Config) -> int:
    """The channel the scenario's attack injects into, as an isolation hypothesis: actuator
    for ``attack.target=actuator`` (the covert attack's injection included), else sensor."""
    return ACTUATOR if cfg.attack.target == "actuator" else SENSOR


@torch.no_grad()
def step_times_ms(
    cfg: Config, *, policy: Policy | None, norm_state: dict | None, seed: int
) -> np.ndarray:
    """Policy forward + control law of each step of one episode at batch size 1, in ms.

    An explicit loop, not ``env.rollout``: each step is timed between the policy call and
    the controller's ``last_compute_ns`` of that same step (rollout's callback skips the
    last step), and the trajectory itself is not wanted; the first steps are not counted.
    """
    env = make_env(cfg, 1, attacks=list(cfg.eval.scenarios), seed=seed)
    ctrl = _prepare(env, norm_state)
    act = policy if policy is not None else zero_policy(env)
    steps = cfg.eval.timing_steps or cfg.episode.steps
    td = env.reset()
    times = []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for i in range(steps + 5):
            t0 = time.perf_counter_ns()
            td = act(td)
            t_policy = time.perf_counter_ns() - t0
            td, td_next = env.step_and_maybe_reset(td)
            if i >= 5:  # the first steps pay one-off allocation and dispatch costs
                times.append(t_policy + ctrl.last_compute_ns)
            td = td_next
    return np.asarray(times, dtype=float) / 1e6


def evaluate(
    cfg: Config,
    *,
    policy: Policy | None = None,
    norm_state: dict | None = None,
    train_time_s: float = 0.0,
    cpu_pct: float = float("nan"),
    train_cpu_s: float = 0.0,
    progress: Callable[[str], None] | None = None,
) -> EvalResult:
    """Run the suite; ``policy=None`` evaluates the controller as configured (zero action).

    Args:
        cfg: validated config.
        policy: deterministic policy reading ``"observation"``, writing ``"action"``.
        norm_state: the wrapper's observation-normaliser state saved with the policy.
        train_time_s, cpu_pct, train_cpu_s: compute-cost KPIs of the training phase (wall
            time, mean CPU %, CPU seconds), copied to the rows.
        progress: called with a short message per scenario.
    """
    seed = cfg.seed + cfg.eval.seed_offset
    results = []
    names = [*cfg.eval.scenarios, *cfg.eval.heldout]
    rungs = ladder_names(cfg, names, progress)
    for sc in (*names, *rungs):
        t0 = time.perf_counter()
        res = run_scenario(cfg, sc, policy=policy, norm_state=norm_state, seed=seed)
        results.append(_kpis_only(res) if sc in rungs else res)
        if progress is not None:
            progress(_progress_line(res, time.perf_counter() - t0))
    times = step_times_ms(cfg, policy=policy, norm_state=norm_state, seed=seed)
    costs = {"train_time_s": train_time_s, "train_cpu_s": train_cpu_s, "cpu_pct": cpu_pct}
    n = len(names)
    return eval_result(cfg, results[:n], times, costs, rungs=results[n:])


def ladder_names(cfg: Config, names: Sequence[str], progress=None) -> list[str]:
    """The rungs of ``eval.magnitudes`` for the scenarios ``names``; the scenarios without a
    magnitude (``none``, ``dos``, ``replay``, ...) are named to ``progress``, skipped."""
    if not cfg.eval.magnitudes:
        return []
    rungs, skipped = ladder(cfg, names)
    if skipped and progress is not None:
        progress(f"  magnitude ladder: {', '.join(skipped)} skipped (no magnitude to scale)")
    return rungs


def _kpis_only(res: ScenarioResult) -> ScenarioResult:
    """A rung's result without its trajectories and ROC (only its KPI row is kept)."""
    return replace(res, arrays={}, roc=[])


def _progress_line(res: ScenarioResult, seconds: float) -> str:
    tag = " (held out)" if get_scenario(parse_rung(res.scenario)[0]).heldout else ""
    return (
        f"  {res.scenario:<10} mse={res.kpis['mse']:.4f} rei={res.kpis['rei']:.3f} "
        f"({seconds:.1f} s){tag}"
    )


def eval_result(
    cfg: Config,
    results: list[ScenarioResult],
    times: np.ndarray,
    costs: dict,
    rungs: Sequence[ScenarioResult] = (),
) -> EvalResult:
    """The :class:`EvalResult` of the scenarios' results, the step times (ms) and the
    training-phase costs (``train_time_s``, ``train_cpu_s``, ``cpu_pct``): the ``kpis.csv`` rows
    (the ladder's ``rungs`` last, outside ``all`` and ``all_heldout``)."""
    step_ms = float(times.max())
    fixed = cfg.attack.timing == "fixed"
    window = cfg.attack.window(cfg.episode.steps) if fixed else None
    out = EvalResult(results, step_ms, cfg.plant.Ts, window, rungs=list(rungs))
    extra = {
        "step_time_max_ms": step_ms,
        "step_time_mean_ms": float(times.mean()),
        "step_time_p99_ms": float(np.percentile(times, 99)),
        "train_time_s": costs["train_time_s"],
        "train_cpu_s": costs["train_cpu_s"],
        "cpu_pct": costs["cpu_pct"],
    }
    for res in results:
        out.rows.append(_row(res, extra))
    n_in = len(cfg.eval.scenarios)
    out.rows.append(_mean_row("all", results[:n_in], extra))
    if cfg.eval.heldout:
        out.rows.append(_mean_row("all_heldout", results[n_in:], extra))
    out.rows += [_row(res, extra) for res in rungs]
    return out


def _row(res: ScenarioResult, extra: dict) -> dict:
    """The ``kpis.csv`` row of one scenario."""
    return {
        "scenario": res.scenario,
        **res.kpis,
        **extra,
        "mpc_fallbacks": res.fallbacks,
        **res.detection,
    }


class GroupedPolicy(nn.Module):
    """One policy per seed over a seed-set batch: split by group, apply each, concatenate.

    The batch is ``len(policies)`` groups of ``per`` rows (group ``k``: rows ``k * per ..
    (k + 1) * per - 1``, the layout of ``make_env(..., seeds=...)``); policy ``k`` reads
    group ``k``'s ``"observation"`` (``[per, d]``) and writes its ``"action"``, so each group
    gets exactly what its policy gives at batch size ``per``. The reference for a stacked
    (batched) policy, and what :func:`evaluate_seeds` uses when none is given.

    Args:
        policies: the deterministic policy of each seed (reading ``"observation"``, writing
            ``"action"``).
        per: rows (episodes) per group.
    """

    def __init__(self, policies: Sequence[Policy], per: int):
        super().__init__()
        self.policies = list(policies)
        modules = [p for p in self.policies if isinstance(p, nn.Module)]
        self.modules_ = nn.ModuleList(modules)  # so .eval() / .to() reach them
        self.per = int(per)
        # a TensorDictModule "observation" -> "action" is applied as its module on the
        # tensor: what it computes, without a TensorDict per group and step
        self._tensor_fns = [_observation_to_action(p) for p in self.policies]

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get("observation")
        n = len(self.policies) * self.per
        if obs.shape[0] != n:
            raise ValueError(
                f"GroupedPolicy: observation of {obs.shape[0]} rows, expected {n} "
                f"({len(self.policies)} groups x {self.per})"
            )
        actions = []
        for k, (policy, fn) in enumerate(zip(self.policies, self._tensor_fns, strict=True)):
            rows = slice(k * self.per, (k + 1) * self.per)
            if fn is not None:
                actions.append(fn(obs[rows]))
                continue
            sub = TensorDict({"observation": obs[rows]}, batch_size=[self.per])
            actions.append(policy(sub).get("action"))
        td.set("action", torch.cat(actions))
        return td


def _observation_to_action(policy) -> Callable | None:
    """The module of a plain ``TensorDictModule`` reading ``"observation"`` and writing
    ``"action"`` (no hooks); ``None`` for any other policy (it is called on a TensorDict)."""
    if type(policy) is not TensorDictModule:
        return None
    if list(policy.in_keys) != ["observation"] or list(policy.out_keys) != ["action"]:
        return None
    hooks = (policy._forward_hooks, policy._forward_pre_hooks, policy._backward_hooks)
    return None if any(hooks) else policy.module


def _per_seed(value, n: int, name: str) -> list:
    """``value`` as one entry per seed: a list of ``n`` as it is, a scalar repeated."""
    if isinstance(value, (list, tuple)):
        if len(value) != n:
            raise ValueError(f"evaluate_seeds: {name} has {len(value)} entries, needs {n} (seeds)")
        return list(value)
    return [value] * n


def scenario_batches(cfg: Config, names: Sequence[str]) -> list[list[str]]:
    """The scenarios ``names`` in groups that one environment can run side by side.

    Scenarios share an env when their attacks have the same target, timing mode and
    magnitude mode (the sensor and the actuator path are different transforms); every group
    of the env draws what the scenario's own env draws (a type that draws every step, the
    noise attack, draws for its own groups only). Groups keep the order of first appearance.
    """
    batches: dict[tuple, list[str]] = {}
    for name in names:
        a = scenario_config(cfg, name).attack
        batches.setdefault((a.target, a.timing, a.magnitudes), []).append(name)
    return list(batches.values())


class _Chunked:
    """``policy`` applied to each of ``n`` equal consecutive chunks of the batch: each chunk
    gets what the policy gives the batch of one scenario's env."""

    def __init__(self, policy: Policy, n: int):
        self.policy, self.n = policy, int(n)

    def __call__(self, td: TensorDictBase) -> TensorDictBase:
        if self.n == 1:
            return self.policy(td)
        obs = td.get("observation")
        per = obs.shape[0] // self.n
        actions = [
            self.policy(TensorDict({"observation": obs[j * per : (j + 1) * per]}, [per])).get(
                "action"
            )
            for j in range(self.n)
        ]
        td.set("action", torch.cat(actions))
        return td


@torch.no_grad()
def run_scenario_seeds(
    cfg: Config,
    scenario: str | Sequence[str],
    seeds: Sequence[int],
    *,
    policy: Policy | None,
    norm_states: Sequence[dict | None],
) -> list[ScenarioResult] | list[list[ScenarioResult]]:
    """:func:`run_scenario` of every seed in one env of ``len(seeds) * eval.episodes`` episodes.

    Group ``k`` is seed ``seeds[k]``'s evaluation: run seed ``seeds[k]``, generator seeded
    ``seeds[k] + eval.seed_offset``, normaliser ``norm_states[k]`` (frozen); ``policy``
    acts on the whole batch (a :class:`GroupedPolicy` or a stacked one; ``None``: the zero
    action). Returns one :class:`ScenarioResult` per seed.

    ``scenario`` a list (one of :func:`scenario_batches`): the scenarios side by side in one
    env, ``len(scenario) * len(seeds)`` groups (scenario-major), each exactly the group of
    its scenario's own env; ``policy`` is applied to each scenario's part of the batch.
    Returns, per scenario, the list per seed.
    """
    names = [scenario] if isinstance(scenario, str) else list(scenario)
    E, S, J = cfg.eval.episodes, len(seeds), len(names)
    off = cfg.eval.seed_offset
    cfgs = [scenario_config(cfg, n) for n in names]
    group_seeds = [s + off for _ in names for s in seeds]
    run_seeds = [s for _ in names for s in seeds]
    if J == 1:
        env = make_env(cfgs[0], E, attacks=[cfgs[0].attack.name], seeds=group_seeds,
                       run_seeds=run_seeds)  # fmt: skip
    else:
        groups = [c.attack for c in cfgs for _ in seeds]
        env = make_env(cfgs[0], E, seeds=group_seeds, run_seeds=run_seeds, attack_groups=groups)
    ctrl = controller_of(env)
    for j in range(J):
        for k, state in enumerate(norm_states):
            if state is not None:
                ctrl.norm.load_group_state(j * S + k, state)
    ctrl.freeze_norm(True)
    act = _Chunked(policy, J) if policy is not None else zero_policy(env)
    fallbacks0 = list(ctrl.group_fallbacks)
    arrays = rollout_arrays(cfg, env, act)
    out: list[list[ScenarioResult]] = []
    for j, name in enumerate(names):
        per_seed = []
        for k in range(S):
            g = j * S + k
            rows = slice(g * E, (g + 1) * E)
            mine = {key: np.ascontiguousarray(a[rows]) for key, a in arrays.items()}
            fallbacks = int(ctrl.group_fallbacks[g] - fallbacks0[g])
            per_seed.append(scenario_result(cfg, name, mine, ctrl.param_names, fallbacks))
        out.append(per_seed)
    return out[0] if isinstance(scenario, str) else out


def evaluate_seeds(
    cfg: Config,
    seeds: Sequence[int],
    *,
    policies: Sequence[Policy] | None = None,
    norm_states: Sequence[dict | None] | None = None,
    batched_policy: Policy | None = None,
    train_time_s: float | Sequence[float] = 0.0,
    cpu_pct: float | Sequence[float] = float("nan"),
    train_cpu_s: float | Sequence[float] = 0.0,
    progress: Callable[[str], None] | Sequence[Callable[[str], None] | None] | None = None,
) -> list[EvalResult]:
    """:func:`evaluate` of every seed of ``seeds`` at once: one env for all seeds and for each
    group of scenarios that can run side by side (:func:`scenario_batches`).

    Result ``k`` is ``evaluate(cfg with seed=seeds[k], policy=policies[k],
    norm_state=norm_states[k])``: bit for bit for a baseline (no policy) in every KPI and
    trajectory but the measured timing KPIs; with trained policies the same up to float
    rounding if ``batched_policy`` computes in another order (the default, a
    :class:`GroupedPolicy` of ``policies``, is exact). The step-time KPIs are measured per
    seed with its own policy at batch size 1 (:func:`step_times_ms`). Not with a detector.

    Args:
        cfg: validated config (its ``seed`` is ignored; the seeds are ``seeds``).
        seeds: the run seeds.
        policies: each seed's deterministic policy; ``None`` evaluates the controller as
            configured (zero action).
        norm_states: each seed's normaliser state saved with its policy (entries may be
            ``None``).
        batched_policy: one module for the whole batch (``"observation"`` ``[S * E, d]`` to
            ``"action"``, group ``k`` = rows ``k * E .. (k + 1) * E - 1``); needs ``policies``
            (for the step times).
        train_time_s, cpu_pct, train_cpu_s: the training costs, one per seed or one for all.
        progress: called with a short message per scenario and seed; a list gives each
            seed its own (its messages are those of :func:`evaluate`).
    """
    seeds = [int(s) for s in seeds]
    S = len(seeds)
    if cfg.detector.name != "none":
        raise ValueError(
            f"detector={cfg.detector.name} is not allowed in evaluate_seeds (the calibration "
            "is per seed): evaluate each seed with evaluate()"
        )
    if batched_policy is not None and policies is None:
        raise ValueError("evaluate_seeds: batched_policy needs policies (the per-seed step times)")
    pols = _per_seed(policies, S, "policies") if policies is not None else [None] * S
    norms = _per_seed(norm_states, S, "norm_states") if norm_states is not None else [None] * S
    costs = [
        {"train_time_s": a, "cpu_pct": b, "train_cpu_s": c}
        for a, b, c in zip(
            _per_seed(train_time_s, S, "train_time_s"),
            _per_seed(cpu_pct, S, "cpu_pct"),
            _per_seed(train_cpu_s, S, "train_cpu_s"),
        )
    ]
    say = _seed_progress(progress, seeds)
    act = batched_policy
    if act is None and policies is not None:
        act = GroupedPolicy(pols, cfg.eval.episodes)
    names = [*cfg.eval.scenarios, *cfg.eval.heldout]
    nominal = len(names)
    rung_names = ladder_names(cfg, names, lambda msg: [say(k, msg) for k in range(S)])
    rungs = set(rung_names)
    names += rung_names
    done: dict[str, tuple[list[ScenarioResult], float]] = {}
    told = 0  # progress lines go out in the suite's order, as each is complete
    for batch in scenario_batches(cfg, names):
        t0 = time.perf_counter()
        per_sc = run_scenario_seeds(cfg, batch, seeds, policy=act, norm_states=norms)
        seconds = (time.perf_counter() - t0) / len(batch)  # a scenario's share of its env
        for name, per_seed in zip(batch, per_sc, strict=True):
            if name in rungs:  # (only a rung's KPIs are kept)
                per_seed = [_kpis_only(r) for r in per_seed]
            done[name] = (per_seed, seconds)
        while told < len(names) and names[told] in done:
            per_seed, sec = done[names[told]]
            for k, res in enumerate(per_seed):
                say(k, _progress_line(res, sec))
            told += 1
    results = [[done[name][0][k] for name in names] for k in range(S)]
    out = []
    for k, s in enumerate(seeds):
        cfg_k = replace(cfg, seed=s)
        off = cfg.eval.seed_offset
        times = step_times_ms(cfg_k, policy=pols[k], norm_state=norms[k], seed=s + off)
        res_k = results[k]
        out.append(eval_result(cfg_k, res_k[:nominal], times, costs[k], rungs=res_k[nominal:]))
    return out


def _seed_progress(progress, seeds: list[int]) -> Callable[[int, str], None]:
    """``say(k, message)``: the seed's own callable, or the shared one with a seed tag."""
    if progress is None:
        return lambda k, msg: None
    if callable(progress):
        return lambda k, msg: progress(f"[seed {seeds[k]}]{msg}")
    calls = _per_seed(progress, len(seeds), "progress")
    return lambda k, msg: calls[k](msg) if calls[k] is not None else None


def _mean_row(name: str, results: list[ScenarioResult], extra: dict) -> dict:
    """Mean of the scenarios' KPIs (``mpc_fallbacks``: the total); ``all``, ``all_heldout``."""
    row = {"scenario": name}
    for key in kpi.KPI_KEYS:
        row[key] = float(np.mean([r.kpis[key] for r in results]))
    row.update(extra, mpc_fallbacks=sum(r.fallbacks for r in results))
    row.update(kpi_detection.mean_rows([r.detection for r in results]))
    return row


def write_roc(result: EvalResult, out_dir: Path) -> Path | None:
    """``roc.csv``: detection KPIs per scenario over a range of thresholds (runs with a detector)."""
    rows = [row for res in result.scenarios for row in res.roc]
    if not rows:
        return None
    return write_rows(out_dir / "roc.csv", ROC_COLUMNS, rows)


def _text(values: np.ndarray) -> list[str]:
    """``repr(float(v))`` of every value, flattened (``tolist`` gives python floats: same text)."""
    return list(map(repr, values.astype(float).ravel().tolist()))


def _ints(values: np.ndarray) -> list[str]:
    return list(map(str, values.astype(np.int64).ravel().tolist()))


def _scenario_rows(res: ScenarioResult, Ts: float) -> list[tuple]:
    """The ``trajectories.csv`` rows of one scenario, episode-major (as text, column-wise).

    The same text as formatting each cell on its own (``repr(float(x))``, ``int(x)``), built a
    column at a time: a job writes 13 scenarios x 16 episodes x 300 steps of them.
    """
    a = res.arrays
    E, N = a["y"].shape
    cols = [[res.scenario] * (E * N), _ints(np.repeat(np.arange(E), N))]
    cols.append(_ints(np.tile(np.arange(N), E)))
    cols.append(list(map(repr, traj_summary.step_times(N, Ts))) * E)
    cols += [_text(a[k]) for k in ("r", "y", "y_meas", "u", "d", "tau")]
    cols += [_ints(a["attack"]), _ints(np.repeat(a["k_a"], N)), _ints(np.repeat(a["k_b"], N))]
    idx = {name: i for i, name in enumerate(res.param_names)}
    for p in PARAM_COLUMNS:
        cols.append(_text(a["params"][:, :, idx[p]]) if p in idx else [""] * (E * N))
    if "alarm" in a:
        cols += [_ints(a["alarm"]), _text(a["det_stat"])]
    else:
        cols += [[""] * (E * N)] * 2
    return list(zip(*cols))


def write_csvs(result: EvalResult, out_dir: Path) -> tuple[Path, Path]:
    """``kpis.csv``, ``roc.csv`` and ``trajectories.csv`` (docs/model.md, Outputs) into
    ``out_dir``, in that order (the small, precious files first: a full disk loses the least),
    each written atomically, and the report's summary of the trajectories
    (:mod:`cps_bench.evaluation.traj_summary`)."""
    kpi_path = write_kpis(result, out_dir)
    write_roc(result, out_dir)
    return write_trajectories(result, out_dir), kpi_path


def write_kpis(result: EvalResult, out_dir: Path) -> Path:
    """``out_dir/kpis.csv``: one row per scenario, then ``all`` and ``all_heldout``."""
    return write_rows(out_dir / "kpis.csv", CSV_COLUMNS, result.rows)


def write_trajectories(result: EvalResult, out_dir: Path) -> Path:
    """``out_dir/trajectories.csv`` (atomically) and its summary for the report."""
    traj_path = out_dir / "trajectories.csv"
    header = ["scenario", "episode", "k", "t", *TRAJ_FIELDS, *WINDOW_FIELDS, *PARAM_COLUMNS]
    with atomic.open_atomic(traj_path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow([*header, *DETECTOR_FIELDS])
        for res in result.scenarios:
            rows = _scenario_rows(res, result.Ts)
            if set(res.scenario) & set(',"\r\n'):  # a name csv would quote
                w.writerows(rows)
            else:  # numbers and plain names: csv's own text, joined directly
                f.write("".join(",".join(row) + "\r\n" for row in rows))
    traj_summary.write(traj_path, result.scenarios, result.Ts)
    return traj_path


def format_table(rows: list[dict]) -> str:
    """The KPI table as aligned text, for the terminal."""
    cols = {
        "mse": "mse",
        "iae": "iae",
        "du": "du",
        "adc_ratio": "adc_ratio",
        "mam": "mam",
        "rei": "rei",
        "t_rec_s": "t_rec_s",
        "recovered": "recovered",
        "step_time_max_ms": "step_ms",
        "mpc_fallbacks": "fallbacks",
    }
    if any(np.isfinite(r.get("false_alarms_per_min", np.nan)) for r in rows):
        cols.update(det_rate="det_rate", false_alarms_per_min="fa_per_min", det_delay_s="delay_s")
    lines = [f"{'scenario':<9}" + "".join(f"{h:>11}" for h in cols.values())]
    for r in rows:
        cells = [f"{r['scenario']:<9}"]
        for c in cols:
            v = r[c]
            cells.append(f"{v:>11.4g}" if isinstance(v, float) else f"{v:>11}")
        lines.append("".join(cells))
    return "\n".join(lines)
