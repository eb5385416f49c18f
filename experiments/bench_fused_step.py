"""What one fused step would give: the RL-PID step's arithmetic as one pure torch function.

``make_fused_step(env)`` writes the step of ``bench_env.py``'s environment (LPV plant, lossy
channel, the training attack mix on the sensor, RL-PID with incremented gains, the paper's
observation, ``lya`` reward) as one function of tensors. The state goes in and comes out;
the four draws of a step (channel noise, drop, delay, attack noise) are taken outside it,
from the environment's own generator and in the environment's order. That makes the function
a candidate for ``torch.compile`` as one graph (the generator calls cannot be traced). A
reset is the environment's own (``env.reset()``, the state read back). The script checks the
function, eager and compiled, against ``make_env``'s env over two episodes and a reset, with
the same actions; every observation and reward must be equal bit for bit (exit 1 if not).
It then times, interleaved in one process (one torch thread and CPU ms per step unless
``--threads`` asks for more, then wall ms; medians):

* ``env``: ``make_env``'s environment through ``step_and_maybe_reset`` (what ``bench_env.py``
  calls ``full``);
* ``env_fused_eager``, ``env_fused_compiled`` and ``env_fused_aot``: that environment with
  its step replaced by the function (:func:`install`: the state read from and written back to
  the components' buffers, the step's tensordict built, resets and ``step_and_maybe_reset``
  the env's own), checked equal to ``env`` in every entry of every step and in the final
  state dict. ``compiled`` is ``torch.compile`` (one graph); ``aot`` is the function compiled
  ahead of time for the batch size (:func:`aot_fused_step`: ``torch.export``, AOTInductor,
  called through its loader without dynamo's guards);
* ``fused_eager``, ``fused_compiled`` and ``fused_aot``: the function with its draws alone,
  no TensorDicts and no TorchRL step (what the arithmetic of a step can cost);
* ``numpy``: ``experiments/numpy_env.py``'s float64 kernel.

The compile times are in ``check_compiled_s`` (the first call at each size compiles) and
``compile_aot_s``; one call on fixed inputs and the four draws alone are in
``compiled_call_us``, ``aot_call_us`` and ``draws_us``.

    python experiments/bench_fused_step.py --out experiments/results/bench_fused_step.json
"""

from __future__ import annotations

import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from cps_bench.assembly import make_env
from cps_bench.config import load
from cps_bench.controllers.pid import PIDWrapper
from cps_bench.envs.plants.lpv import LPVPlant
from cps_bench.registry import ATTACKS

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from experiments.bench_common import interleaved_cpu_ms, size_parser, tree_diff  # noqa: E402
from experiments.bench_env import kernel_stepper, stepper  # noqa: E402
from experiments.numpy_env import PAPER_TASK, CPSKernel  # noqa: E402

OVERRIDES = ["controller=pid", "reward=lya", "channel=lossy", *PAPER_TASK]
SIDES = (
    "env", "env_fused_eager", "env_fused_compiled", "env_fused_aot", "fused_eager",
    "fused_compiled", "fused_aot", "numpy",
)  # fmt: skip
CHECKS = ("eager", "compiled", "aot", "env_eager", "env_compiled", "env_aot")
STATE = (
    "x", "k", "params", "integ", "deriv", "e_prev", "u", "pend_val", "pend_idx", "last_val",
    "last_idx", "now", "hold", "n_sum", "n_sq", "n_count", "r_integ", "r_uprev", "y0",
)  # fmt: skip


def check_task(env) -> None:
    """The function covers this task only: refuse anything else with the reason."""
    plant = env.base_env
    channel, attack, ctrl, reward = list(env.transform)
    pc, rc = plant.cfg, reward.cfg
    ok = (
        type(plant) is LPVPlant
        and pc.tau_schedule == "episode"
        and channel.cfg.enabled
        and not attack.actuator
        and type(ctrl) is PIDWrapper
        and ctrl.action_map.mode == "increment"
        and ctrl.features is None
        and not ctrl.emit_raw
        and rc.name == "lya"
        and rc.shaping_gamma == 1.0
        and rc.du_penalty == "abs"
        and not rc.cost
        and "replay" not in attack.types
    )
    if not ok:
        raise ValueError(f"the fused step covers {OVERRIDES} only")


SECTIONS = ("pid", "plant", "channel", "attack", "observation", "reward")


def make_fused_step(env, *, sections: bool = False):
    """``step(fixed, state, noise, drop, delay, attack_noise, action) -> (state, obs, reward)``.

    ``sections``: a graph break between the parts of the step (:data:`SECTIONS`, in order),
    so that ``torch.compile`` makes one kernel of each (``compile_probe.py`` times them); the
    arithmetic is the same."""
    cut = torch._dynamo.graph_break if sections else (lambda: None)
    plant = env.base_env
    channel, attack, ctrl, reward = list(env.transform)
    pc, ch, cc, rc = plant.cfg, channel.cfg, ctrl.cfg, reward.cfg
    Ts, N, S = pc.Ts, plant.n_steps, channel.slots
    low, high = ctrl.param_low, ctrl.param_high
    r_table, s_table, bias = plant.r_table, plant.s_table, channel.bias_table
    wrap, succ = channel.wrap, channel.succ
    eps, clip, ad = ctrl.norm.eps, ctrl.norm.clip, cc.alpha_d

    def step(f: dict, s: dict, noise, drop, delay, att_noise, action):
        # the PID wrapper (inverse path): gains, then the law on the measurement
        y0, k = s["y0"], s["k"]
        r0 = r_table.index_select(0, k)
        e = r0 - y0
        params = torch.clamp(s["params"] + action, low, high)
        integ = (s["integ"] + e * Ts).clamp(-cc.i_max, cc.i_max)
        deriv = (1.0 - ad) * s["deriv"] + (ad / Ts) * (e - s["e_prev"])
        kp, ki, kd = params.unbind(-1)
        u = (kp * e + ki * integ + kd * deriv).clamp(pc.u_min, pc.u_max)
        cut()
        # the plant
        x = f["a"] * s["x"] + f["b"] * u.clamp(pc.u_min, pc.u_max)
        k = k + 1
        last = k >= N
        cut()
        # the channel: the packet's arrival row, the newest arrival, the drift
        row = wrap.index_select(0, s["now"] + delay).masked_fill(drop < ch.p_drop, S).unsqueeze(0)
        pend_val = s["pend_val"].scatter(0, row, (x + ch.noise_std * noise).unsqueeze(0))
        pend_idx = s["pend_idx"].scatter(0, row, k.unsqueeze(0))
        now = s["now"].unsqueeze(0)
        cand_idx, cand_val = pend_idx.gather(0, now)[0], pend_val.gather(0, now)[0]
        pend_idx = pend_idx.scatter(0, now, -1)
        fresh = cand_idx > s["last_idx"]
        last_val = torch.where(fresh, cand_val, s["last_val"])
        last_idx = torch.where(fresh, cand_idx, s["last_idx"])
        y = last_val + bias.index_select(0, k.clamp(max=N))
        cut()
        # the attack effects in the registry's order: drift, noise, DoS, FDI
        window = (k >= f["k_a"]) & (k < f["k_b"])
        ym = torch.where(window, y + f["c_drift"] * (k - f["k_a"]).to(y.dtype), y)
        ym = torch.where(window, ym + f["c_noise"] * att_noise, ym)
        hold = torch.where(k == f["k_a"], y, s["hold"])
        ym = torch.where(window & f["dos_mine"], hold, ym)
        ym = torch.where(window, ym + f["c_fdi"], ym)
        cut()
        # the observation: running normaliser (float64 sums), scaled gains, s_k
        kk = k.clamp(max=N)
        r, sk = r_table.index_select(0, kk), s_table.index_select(0, kk)
        z = torch.stack([ym, r, r - ym, u])
        n_sum = s["n_sum"] + z.sum(-1, dtype=torch.float64)
        n_sq = s["n_sq"] + (z * z).sum(-1, dtype=torch.float64)
        n_count = s["n_count"] + z.shape[-1]
        mean = n_sum / n_count
        var = (n_sq / n_count - mean.square()).clamp(min=0.0)
        loc = mean.to(z.dtype).unsqueeze(-1)
        scale = (var + eps).sqrt().reciprocal().to(z.dtype).unsqueeze(-1)
        zn = ((z - loc) * scale).clamp(-clip, clip)
        pf = (params - low) / (high - low)
        obs = torch.cat([zn, pf.T, sk.unsqueeze(0)]).T
        cut()
        # the reward: lya, effort, the terminal reward at the last step
        en = r - ym
        ri = (s["r_integ"] + en * Ts).clamp(-rc.i_max, rc.i_max)
        v_prev = e * e + rc.lambda_i * s["r_integ"] * s["r_integ"]
        rew = rc.kappa * (v_prev - (en * en + rc.lambda_i * ri * ri))
        rew = rew - (rc.beta_du * (u - s["r_uprev"]).abs() + rc.gamma_u * u * u)
        p_obs = (1.0 - (en.abs() / rc.e_max).clamp(max=1.0)).clamp(min=0.0)
        rew = torch.where(last, rew + (rc.r_fail + (rc.r_win - rc.r_fail) * p_obs), rew)
        new = dict(
            x=x, k=k, params=params, integ=integ, deriv=deriv, e_prev=e, u=u,
            pend_val=pend_val, pend_idx=pend_idx, last_val=last_val, last_idx=last_idx,
            now=succ.index_select(0, s["now"]), hold=hold, n_sum=n_sum, n_sq=n_sq,
            n_count=n_count, r_integ=ri, r_uprev=u, y0=ym,
        )  # fmt: skip
        extra = dict(u_sat=u.clamp(pc.u_min, pc.u_max), r=r, s=sk, active=window & f["attacked"])
        return new, obs, rew, extra | {"last": last}

    return step


def aot_fused_step(env, directory: str | Path):
    """The fused step ahead-of-time compiled for ``env``'s batch size: ``torch.export`` of
    the function, AOTInductor's package (written under ``directory``), called through its
    loader on a flat list of tensors; the same signature as :func:`make_fused_step`'s.

    AOTInductor runs the generated kernel without dynamo's guards and Python wrapper, which
    cost ``torch.compile``'s call about 60 µs here even for a five-op function
    (``compile_probe.py``)."""
    step = make_fused_step(env)
    fixed, state = read_state(env, env.reset().get("y_meas"))
    draws = draw(torch.Generator().manual_seed(0), env.batch_size[0], env.transform[0].slots)
    nf, ns = len(fixed), len(state)
    keys: dict = {}

    class Step(torch.nn.Module):
        def forward(self, *flat):
            f, s = dict(zip(fixed, flat[:nf])), dict(zip(state, flat[nf : nf + ns]))
            new, obs, rew, extra = step(f, s, *flat[nf + ns :])
            keys["new"], keys["extra"] = list(new), list(extra)
            return (*new.values(), obs, rew, *extra.values())

    example = (*fixed.values(), *state.values(), *draws, env.action_spec.rand())
    program = torch.export.export(Step(), example)
    path = Path(directory) / f"fused_step_{env.batch_size[0]}.pt2"
    package = torch._inductor.aoti_compile_and_package(program, package_path=str(path))
    run = torch._inductor.aoti_load_package(package).loader.run
    nk, ek = keys["new"], keys["extra"]
    n = len(nk)

    def fused(f: dict, s: dict, *rest):
        out = run([*f.values(), *s.values(), *rest])
        return dict(zip(nk, out[:n])), out[n], out[n + 1], dict(zip(ek, out[n + 2 :]))

    return fused


def parts(env) -> tuple:
    """``(plant, channel, attack, wrapper, reward, {attack type: effect})`` of ``env``."""
    channel, attack, ctrl, reward = list(env.transform)
    return env.base_env, channel, attack, ctrl, reward, dict(zip(ATTACKS.names(), attack.effects))


def read_state(env, y0, *, copy: bool = True, of: tuple | None = None) -> tuple[dict, dict]:
    """``(fixed, state)`` of ``env`` now, ``y0`` its last measurement; copies unless ``copy``
    is false (then the components' own tensors, which the fused step never changes). ``of``:
    :func:`parts` of ``env``, looked up once by a caller that reads every step."""
    plant, channel, attack, ctrl, reward, eff = of if of is not None else parts(env)
    a, b = plant._coefficients(plant.tau_at(plant.st.k))
    fixed = dict(
        a=a, b=b, k_a=attack.timing.k_a, k_b=attack.timing.k_b, c_drift=eff["drift"].coef,
        c_noise=eff["noise"].coef, c_fdi=eff["fdi"].coef, dos_mine=eff["dos"].mine,
        attacked=attack.attacked,
    )  # fmt: skip
    cs, ks = ctrl.st, channel.st
    state = dict(
        x=plant.st.x, k=plant.st.k, params=cs.params, integ=cs.integ, deriv=cs.deriv,
        e_prev=cs.e_prev, u=cs.u, pend_val=ks.pend_val, pend_idx=ks.pend_idx,
        last_val=ks.last_val, last_idx=ks.last_idx, now=ks.now, hold=eff["dos"]._buffers["hold"],
        n_sum=ctrl.norm.sum, n_sq=ctrl.norm.sum_sq, n_count=ctrl.norm.count,
        r_integ=reward.st.integ, r_uprev=reward.st.u_prev, y0=y0,
    )  # fmt: skip
    if not copy:
        return fixed, state
    return {k: v.clone() for k, v in fixed.items()}, {k: v.clone() for k, v in state.items()}


def draw(gen: torch.Generator, B: int, S: int) -> tuple:
    """A step's draws in the env's order: channel noise, drop, delay, attack noise."""
    noise, drop = torch.randn(B, generator=gen), torch.rand(B, generator=gen)
    delay = torch.randint(0, S, (B,), generator=gen)
    return noise, drop, delay, torch.randn(B, generator=gen)


def put_norm(norm, state: dict, added: int) -> None:
    """The normaliser's statistics from the fused step's ``state``, ``added`` samples on
    from the ones it holds (its python count follows without reading the tensor)."""
    nb = norm._buffers
    nb["sum"], nb["sum_sq"], nb["count"] = state["n_sum"], state["n_sq"], state["n_count"]
    norm._n, norm._loc = norm._n + added, None


class FusedRunner:
    """Steps ``fn`` (the fused step, eager or compiled) on the state read from ``env``; at
    the end of an episode the environment resets itself (its normaliser given the state)."""

    def __init__(self, env, fn, actions):
        check_task(env)
        self.env, self.fn, self.actions = env, fn, actions
        self.gen, self.B, self.N = env.draws.generator, env.batch_size[0], env.base_env.n_steps
        self.S = env.transform[0].slots
        self.fixed, self.state = read_state(env, env.reset().get("y_meas"))
        self.i = 0

    def __call__(self):
        draws = draw(self.gen, self.B, self.S)
        self.state, obs, rew, _ = self.fn(self.fixed, self.state, *draws, self.actions[self.i & 7])
        self.i += 1
        if self.i % self.N == 0:  # all episodes end together: the env's own reset
            put_norm(self.env.transform[2].norm, self.state, self.N * self.B)
            self.fixed, self.state = read_state(self.env, self.env.reset().get("y_meas"))
        return obs, rew


def install(env, fn):
    """``env`` whose step is ``fn`` (the fused step) on the components' own buffers: it reads
    the state from them, draws, calls ``fn``, writes the state back and builds the step's
    tensordict; resets, ``step_and_maybe_reset`` (``FastStepMDP``) and the state dict stay
    the env's. Bit for bit ``make_env``'s env (:func:`check_env_equal`)."""
    check_task(env)
    of = parts(env)
    plant, channel, attack, ctrl, reward, eff = of
    dos = eff["dos"]
    g, B, S = env.draws.generator, plant.num_envs, channel.slots
    bs, new = env.batch_size, TensorDict._new_unsafe
    pst, cst, kst, rst = plant.st, ctrl.st, channel.st, reward.st

    def _step(td):
        fixed, state = read_state(env, td.get("y_meas"), copy=False, of=of)
        st, obs, rew, ex = fn(fixed, state, *draw(g, B, S), td.get("action"))
        pst.x, pst.k = st["x"], st["k"]
        cst.params, cst.integ, cst.deriv = st["params"], st["integ"], st["deriv"]
        cst.e_prev, cst.u_prev, cst.u = st["e_prev"], cst.u, st["u"]
        kst.pend_val, kst.pend_idx, kst.now = st["pend_val"], st["pend_idx"], st["now"]
        kst.last_val, kst.last_idx = st["last_val"], st["last_idx"]
        dos._buffers["hold"] = st["hold"]
        put_norm(ctrl.norm, st, B)
        rst.integ, rst.u_prev = st["r_integ"], st["r_uprev"]
        last = ex["last"].unsqueeze(-1)
        plant_td = {"y": st["x"], "tau": pst.tau_ep, "u": ex["u_sat"], "k": st["k"]}
        out = {
            "plant": new(plant_td, batch_size=bs),
            "ref": new({"r": ex["r"], "s": ex["s"]}, batch_size=bs),
            "reward": rew.unsqueeze(-1),
            "done": last,
            "terminated": torch.zeros_like(last),
            "truncated": last.clone(),
            "y_meas": st["y0"],
            "attack": new({"active": ex["active"], "id": attack.ids}, batch_size=bs),
            "observation": obs,
            "controller": new({"u": cst.u, "params": cst.params}, batch_size=bs),
        }
        return new(out, batch_size=bs, device=env.device)

    env._step = _step
    return env


def check_env_equal(cfg, num_envs: int, fn, actions, steps: int) -> bool:
    """:func:`install`'s env against ``make_env``'s: every entry of every step, the next
    roots and the state dict at the end."""
    torch.manual_seed(0)
    env = install(make_env(cfg, num_envs, attacks=cfg.train.attacks), fn)
    ref = make_env(cfg, num_envs, attacks=cfg.train.attacks)
    ta, tb = env.reset(), ref.reset()
    for i in range(steps):
        ta.set("action", actions[i & 7])
        tb.set("action", actions[i & 7])
        (oa, ta), (ob, tb) = env.step_and_maybe_reset(ta), ref.step_and_maybe_reset(tb)
        for x, y in ((oa, ob), (ta, tb)):
            keys = list(x.keys(True, True))
            if keys != list(y.keys(True, True)) or not all(
                torch.equal(x.get(k), y.get(k)) for k in keys
            ):
                print(f"  step {i}: the env with the fused step differs", flush=True)
                return False
    return not tree_diff(env.state_dict(), ref.state_dict(), ordered=True)


def check_equal(cfg, num_envs: int, fn, actions, steps: int) -> bool:
    """``fn`` against ``make_env``'s env, same seed and actions: observations, rewards."""
    torch.manual_seed(0)
    env = make_env(cfg, num_envs, attacks=cfg.train.attacks)
    ref = make_env(cfg, num_envs, attacks=cfg.train.attacks)
    run = FusedRunner(env, fn, actions)
    td = ref.reset()
    for i in range(steps):
        obs, rew = run()
        td.set("action", actions[i & 7])
        out, td = ref.step_and_maybe_reset(td)
        if not (
            torch.equal(out["next", "observation"], obs)
            and torch.equal(out["next", "reward"].squeeze(-1), rew)
        ):
            print(f"  step {i}: the fused step differs from the env", flush=True)
            return False
    return True


def numpy_side(cfg, num_envs: int, actions):
    """The float64 numpy kernel with the same actions, as ``bench_env.py`` steps it."""
    kern = CPSKernel(cfg, num_envs, list(cfg.train.attacks))
    kern.reset()
    return kernel_stepper(kern, [a.numpy().astype("float64") for a in actions])


def bench(
    cfg, num_envs: int, compiled, min_time: float, rounds: int, directory, *, wall: bool = False
) -> dict:
    """One size's checks and timings; ``wall``: wall ms per step (``{side}_wall_ms_per_step``)
    in place of CPU ms, for more than one thread."""
    torch.manual_seed(0)
    probe = make_env(cfg, num_envs, attacks=cfg.train.attacks)
    actions = [probe.action_spec.rand() for _ in range(8)]
    eager = make_fused_step(probe)
    t0 = time.perf_counter()
    aot = aot_fused_step(make_env(cfg, num_envs, attacks=cfg.train.attacks), directory)
    compile_aot_s = time.perf_counter() - t0
    steps = 2 * cfg.episode.steps + 7  # two episodes, the reset between them, a few more
    row: dict = {"num_envs": num_envs}
    row["bitwise_equal_eager"] = check_equal(cfg, num_envs, eager, actions, steps)
    t0 = time.perf_counter()
    row["bitwise_equal_compiled"] = check_equal(cfg, num_envs, compiled, actions, steps)
    row["check_compiled_s"] = time.perf_counter() - t0  # includes compiling for this size
    row["bitwise_equal_env_eager"] = check_env_equal(cfg, num_envs, eager, actions, steps)
    row["bitwise_equal_env_compiled"] = check_env_equal(cfg, num_envs, compiled, actions, steps)
    row["compile_aot_s"] = compile_aot_s
    row["bitwise_equal_aot"] = check_equal(cfg, num_envs, aot, actions, steps)
    row["bitwise_equal_env_aot"] = check_env_equal(cfg, num_envs, aot, actions, steps)

    def fused_env(fn):
        return stepper(install(make_env(cfg, num_envs, attacks=cfg.train.attacks), fn), actions)

    fns = {
        "env": stepper(make_env(cfg, num_envs, attacks=cfg.train.attacks), actions),
        "env_fused_eager": fused_env(eager),
        "env_fused_compiled": fused_env(compiled),
        "env_fused_aot": fused_env(aot),
        "fused_eager": FusedRunner(
            make_env(cfg, num_envs, attacks=cfg.train.attacks), eager, actions
        ),
        "fused_compiled": FusedRunner(
            make_env(cfg, num_envs, attacks=cfg.train.attacks), compiled, actions
        ),
        "fused_aot": FusedRunner(make_env(cfg, num_envs, attacks=cfg.train.attacks), aot, actions),
        "numpy": numpy_side(cfg, num_envs, actions),
    }
    clock, unit = (time.perf_counter, "wall") if wall else (time.process_time, "cpu")
    ms, n = interleaved_cpu_ms(fns, min_time=min_time, rounds=rounds, calibrate="env", clock=clock)
    for name, t in ms.items():
        row[f"{name}_{unit}_ms_per_step"] = t
    for name in fns:
        row[f"{name}_over_numpy_speed"] = ms["numpy"] / ms[name]
    row["steps_per_block"], row["rounds"] = n, rounds
    row.update(breakdown(fns["fused_compiled"], compiled, aot, rounds, clock))
    return row


def breakdown(runner: FusedRunner, fn, aot, rounds: int, clock=time.process_time) -> dict:
    """µs of one compiled call on fixed inputs (guards, wrapper and kernel), of one call of
    the ahead-of-time compiled step and of the four draws alone, medians over ``rounds``
    blocks of 300, on ``clock`` (CPU time by default)."""

    def draws():
        return draw(runner.gen, runner.B, runner.S)

    args = (runner.fixed, runner.state, *draws(), runner.actions[0])
    out = {}
    calls = {"compiled_call_us": lambda: fn(*args), "aot_call_us": lambda: aot(*args)}
    for name, call in (*calls.items(), ("draws_us", draws)):
        times = []
        for _ in range(rounds):
            c0 = clock()
            for _ in range(300):
                call()
            times.append((clock() - c0) / 300 * 1e6)
        out[name] = statistics.median(times)
    return out


def report(r: dict, unit: str) -> None:
    size = r["num_envs"]
    cells = "  ".join(f"{k} {r[f'{k}_{unit}_ms_per_step']:.3f}" for k in SIDES)
    checks = " ".join(f"{k} {r[f'bitwise_equal_{k}']}" for k in CHECKS)
    print(f"{size:>6} envs, {unit} ms a step: {cells}; bitwise equal: {checks}", flush=True)
    print(
        f"{'':>6} the compiled call alone {r['compiled_call_us']:.0f} µs, the "
        f"ahead-of-time compiled call {r['aot_call_us']:.0f} µs (compiled in "
        f"{r['compile_aot_s']:.0f} s), the draws {r['draws_us']:.0f} µs",
        flush=True,
    )


def main() -> None:
    ap = size_parser(__doc__, min_time=3.0, rounds=7)
    ap.add_argument(
        "--threads", type=int, default=1, help="torch threads (more than one: wall time)"
    )
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cfg = load(OVERRIDES)
    probe = make_env(cfg, 2, attacks=cfg.train.attacks)
    t0 = time.perf_counter()
    compiled = torch.compile(make_fused_step(probe), fullgraph=True, dynamic=False)
    rows = []
    with tempfile.TemporaryDirectory(prefix="cps_bench_aot_") as directory:
        for size in (int(s) for s in args.sizes.split(",")):
            wall = args.threads > 1
            rows.append(
                bench(cfg, size, compiled, args.min_time, args.rounds, directory, wall=wall)
            )
            report(rows[-1], "wall" if wall else "cpu")
    out = {
        "task": OVERRIDES,
        "torch": torch.__version__,
        "threads": args.threads,
        "total_s": time.perf_counter() - t0,
        "rows": rows,
    }
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.out}")
    if not all(r[f"bitwise_equal_{k}"] for r in rows for k in CHECKS):
        sys.exit(1)


if __name__ == "__main__":
    main()
