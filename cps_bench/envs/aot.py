"""The environment's step compiled ahead of time: ``torch.export`` and AOTInductor.

:func:`compile_ahead` traces :meth:`CPSEnv._fast_core <cps_bench.envs.state.CPSEnv._fast_core>`
(the components' own code: the wrapper's command, an actuator attack, the plant, the channel,
the sensor attack, the observation and the reward) with the components' buffers as inputs
and the buffers it changes as outputs, compiles it to one C++ kernel with AOTInductor and
installs it as the env's fast step. Per step the environment then draws its random numbers
eagerly, in the order the components ask for them (the trace records it), calls the kernel
through the package's loader, and rebinds the buffers; resets, the output tensordict and
TorchRL's ``step_and_maybe_reset`` stay as they are. The result is the eager env's, bit for
bit (``tests/envs/test_aot.py``).

Why not ``torch.compile`` (``CPSEnv.compile`` is refused): it loses state updates of this
step under torch 2.13, and each call of a compiled function pays about 60 µs of guards and
wrapper here, more than the step's arithmetic at 16 episodes
(measured in docs/history.md). An ahead-of-time package has no guards; the Python state
the trace would bake in is checked instead: the normalisers' frozen flags and empty
statistics select the compiled variant (one compile per combination, e.g. when DDPG with
``algo.obs_norm=frozen`` freezes its normaliser); the components' Python numbers and flags
are read again after every reset and loaded state dict, and a change compiles again; and a
step that changes any other Python attribute of a component is refused (:class:`Refused`,
one line; the env is uncompiled and steps eagerly on from where it was). So is a step that
branches on data (the MPC's solve) or draws outside the env's ``Draws``.

What it costs: about 1 s to trace and 10–15 s to compile per batch size and configuration
(in a fresh process); what it gives: ``benchmarks/bench_env.py`` (``aot``). The controller's
compute time (``last_compute_ns``) is not measured inside the kernel; it stays at the value
of the eager step before.

Example (compiling takes seconds, so not run as a doctest)::

    env = make_env(cfg, 16, attacks=cfg.train.attacks)
    compile_ahead(env)   # the fast step now runs the compiled kernel
    uncompile(env)       # back to the eager step
"""

from __future__ import annotations

import contextlib
import copy
import functools
import logging
import tempfile
import warnings
from pathlib import Path

import torch
from torch import nn
from torch.utils._pytree import tree_unflatten

from cps_bench.envs.state import RunningStatistics

# Python attributes a component may change in a step: the normalisers' python copies of
# the count and their loc/scale cache (re-synced from the buffers after each compiled
# step), the wrapper's compute timing (not measured in the kernel)
PYTHON_STATE = frozenset(["_n", "_ns", "_loc", "_scale", "last_compute_ns", "compute_ns_max"])
DRAW_KINDS = ("uniform", "normal", "integers")
# ops whose generated code rounds differently from ATen's kernels (inductor's sqrt is the
# exactly rounded one, ATen's float32 sqrt is not always; exp, log, tanh, pow differ in the
# last bit): the kernel calls ATen's for them, so that the step stays the eager one bit for bit
_aten = torch.ops.aten
EAGER_OPS = (
    _aten.sqrt, _aten.rsqrt, _aten.exp, _aten.expm1, _aten.log, _aten.log1p, _aten.log2,
    _aten.tanh, _aten.sigmoid, _aten.pow, _aten.sin, _aten.cos, _aten.erf, _aten.atan2,
)  # fmt: skip


@contextlib.contextmanager
def _eager_numerics():
    """Inductor lowers :data:`EAGER_OPS` to calls of ATen's kernels while in the context."""
    from torch._inductor import lowering

    saved = {}
    for packet in EAGER_OPS:
        for name in packet.overloads():
            op = getattr(packet, name)
            saved[op] = lowering.lowerings.get(op)
            lowering.lowerings[op] = lowering.fallback_handler(op, add_to_fallback_set=False)
    ir_log = logging.getLogger("torch._inductor.ir")  # "missing a c-shim": the slower call
    level = ir_log.level
    ir_log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        ir_log.setLevel(level)
        for op, low in saved.items():
            if low is None:
                lowering.lowerings.pop(op, None)
            else:
                lowering.lowerings[op] = low


class _Recorder:
    """Draws as the env's own, recording each call's kind, stream name and arguments."""

    def __init__(self, draws):
        self.draws, self.calls = draws, []

    def uniform(self, name, shape):
        self.calls.append(("uniform", name, tuple(shape), None))
        return type(self.draws).uniform(self.draws, name, shape)

    def normal(self, name, shape):
        self.calls.append(("normal", name, tuple(shape), None))
        return type(self.draws).normal(self.draws, name, shape)

    def integers(self, name, high, shape):
        self.calls.append(("integers", name, tuple(shape), high))
        return type(self.draws).integers(self.draws, name, high, shape)


class _Tape:
    """Hands out the traced step's draw inputs, in the recorded order."""

    def __init__(self, calls, values):
        self.calls, self.values, self.i = calls, list(values), 0

    def _next(self, call):
        if self.i >= len(self.calls) or self.calls[self.i] != call:
            raise RuntimeError(f"compile_ahead: the step's draws changed while tracing ({call})")
        self.i += 1
        return self.values[self.i - 1]

    def uniform(self, name, shape):
        return self._next(("uniform", name, tuple(shape), None))

    def normal(self, name, shape):
        return self._next(("normal", name, tuple(shape), None))

    def integers(self, name, high, shape):
        return self._next(("integers", name, tuple(shape), high))


def _patch_draws(draws, source) -> None:
    for kind in DRAW_KINDS:
        setattr(draws, kind, getattr(source, kind))


def _unpatch_draws(draws) -> None:
    for kind in DRAW_KINDS:
        draws.__dict__.pop(kind, None)


def _slots(env) -> list[tuple[str, str]]:
    """``(module path, buffer name)`` of every buffer of the env's modules."""
    return [
        (path, name)
        for path, m in env.named_modules()
        for name, b in m._buffers.items()
        if b is not None
    ]


_SCALARS = (int, float, bool, str, type(None))


def _python_state(env) -> dict:
    """The components' python numbers, flags and strings (also in lists and tuples), by
    ``(module path, name)``; TorchRL's own attributes of the env itself are left out."""
    out = {}
    for path, m in env.named_modules():
        if not path:
            continue
        for name, v in m.__dict__.items():
            if isinstance(v, _SCALARS) or (
                isinstance(v, (tuple, list)) and all(isinstance(x, _SCALARS) for x in v)
            ):
                out[(path, name)] = v
    return out


def _norms(env) -> list[RunningStatistics]:
    return [m for m in env.modules() if isinstance(m, RunningStatistics)]


def _variant(norms: list) -> tuple:
    """What the trace bakes in from the normalisers ``norms``: each one's frozen flag and,
    when frozen, whether any of its statistics are empty (an updating one is never empty
    when it normalises)."""
    return tuple(
        (n.frozen, n.frozen and any(c == 0 for c in getattr(n, "_ns", [n._n]))) for n in norms
    )


def _snapshot(env) -> frozenset:
    """The components' python attributes a step reads and does not change (a reset may):
    what a kernel was traced with."""
    skip = PYTHON_STATE | {"frozen"}  # the normalisers' flag is in _variant's key
    return frozenset((k, repr(v)) for k, v in _python_state(env).items() if k[1] not in skip)


RANDOM_OPS = frozenset(
    ["rand", "randn", "randint", "rand_like", "randn_like", "randint_like", "normal", "uniform",
     "bernoulli", "multinomial", "random", "exponential", "poisson", "randperm"]
)  # fmt: skip


def _unflattener(spec):
    """A function of the flat output list that builds ``spec``'s structure (dicts, tuples,
    lists of leaves), generated once as one expression: faster than ``tree_unflatten``
    (which costs tens of µs a step here). Other node types fall back to ``tree_unflatten``."""
    if not _plain(spec):
        return lambda flat: tree_unflatten(list(flat), spec)
    count = iter(range(spec.num_leaves))

    def expr(node) -> str:
        if node.is_leaf():
            return f"f[{next(count)}]"
        kids = [expr(c) for c in node.children()]
        if node.type is dict:
            return "{" + ", ".join(f"{k!r}: {v}" for k, v in zip(node.context, kids)) + "}"
        inner = ", ".join(kids) + ("," if node.type is tuple and len(kids) == 1 else "")
        return f"({inner})" if node.type is tuple else f"[{inner}]"

    return eval(f"lambda f: {expr(spec)}")  # noqa: S307 (built from the spec's own keys)


def _plain(spec) -> bool:
    """Whether ``spec`` has leaves, tuples, lists and dicts with string keys only."""
    if spec.is_leaf():
        return True
    if spec.type is dict and not all(type(k) is str for k in spec.context):
        return False
    return spec.type in (dict, tuple, list) and all(_plain(c) for c in spec.children())


class Refused(ValueError):
    """A configuration whose step cannot be compiled ahead of time (the reason in one line)."""


class CompiledCore:
    """The env's :meth:`_fast_core` as AOTInductor kernels, one per :func:`_variant`."""

    def __init__(self, env, directory: str | Path | None):
        self.env = env
        self._tmp = None if directory is not None else tempfile.TemporaryDirectory()
        self.directory = Path(directory if directory is not None else self._tmp.name)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.kernels: dict = {}
        self.compiles = 0
        modules = dict(env.named_modules())
        # (the module's own buffer dict, buffer name) of every buffer, in _slots' order
        self._buffers = [(modules[p]._buffers, n) for p, n in _slots(env)]
        self.norms = _norms(env)
        self.draws = env.base_env.draws
        # one object per distinct snapshot: the kernel key then compares by identity, not
        # element by element (an equal snapshot taken at a reset would cost ~10 µs a step)
        self._snapshots: dict = {}
        self.snapshot = self._canonical(_snapshot(env))

    def _canonical(self, snapshot: frozenset) -> frozenset:
        return self._snapshots.setdefault(snapshot, snapshot)

    def __call__(self, y0, r0, k0, action):
        key = (_variant(self.norms), self.snapshot)
        kernel = self.kernels.get(key)
        if kernel is None:
            try:
                kernel = self.kernels[key] = self._build((y0, r0, k0, action))
            except Refused:
                uncompile(self.env)  # the env steps eagerly again
                raise
        run, draw_calls, outputs, spec, tunable = kernel
        inputs = [y0, r0, k0, action] if tunable else [y0, r0, k0]
        inputs += [bufs[n] for bufs, n in self._buffers]
        inputs += [draw() for draw in draw_calls]  # the env's draws, in the eager order
        pieces, new = spec(run(inputs))
        for (bufs, n), t in zip(outputs, new):
            bufs[n] = t
        for norm in self.norms:
            norm.sync_count()
        return pieces

    def __deepcopy__(self, memo):
        return None  # a copy of a compiled env steps eagerly (these kernels move this env)

    def after_reset(self) -> None:
        """A reset may change what the step reads from python attributes: look again."""
        self.snapshot = self._canonical(_snapshot(self.env))

    def _build(self, example: tuple):
        try:
            return self._trace_and_compile(example)
        except Refused:
            raise
        except Exception as e:  # export's and inductor's errors: one line, the type named
            line = str(e).strip().splitlines()[0] if str(e).strip() else ""
            raise Refused(
                f"compile_ahead: this configuration's step cannot be compiled ahead of time "
                f"({type(e).__name__}: {line[:200]}); step it eagerly"
            ) from e

    def _trace_and_compile(self, example: tuple):
        env, scout = self.env, copy.deepcopy(self.env)
        y0, r0, k0, action = example
        tunable = action is not None
        # one eager step of a copy: the draws it asks for and the python state it changes
        rec = _Recorder(scout.base_env.draws)
        _patch_draws(scout.base_env.draws, rec)
        before = _python_state(scout)
        scout._fast_core(y0, r0, k0, action)
        after = _python_state(scout)
        del scout
        changed = sorted(
            f"{p or 'env'}.{n}" for (p, n), v in after.items()
            if before.get((p, n), v) != v and n not in PYTHON_STATE
        )  # fmt: skip
        if changed:
            raise Refused(
                f"compile_ahead: the step changes python state a compiled step cannot keep: "
                f"{', '.join(changed)}; step this configuration eagerly"
            )
        calls = rec.calls
        probe = copy.deepcopy(env)  # traced: a copy at the env's state, its buffers replaced
        pd = probe.base_env.draws
        for norm in _norms(probe):
            norm._loc = None  # loc/scale from the buffers in the kernel, never baked in
        modules = dict(probe.named_modules())
        slots = [(modules[p], n) for p, n in _slots(probe)]
        ns, touched = len(slots), []

        def core(*flat):
            inputs = flat[:4] if tunable else (*flat[:3], None)
            start = 4 if tunable else 3
            clones = []
            for (m, n), x in zip(slots, flat[start : start + ns]):
                c = m._buffers[n] = x.clone()
                clones.append((c, c._version))
            _patch_draws(pd, _Tape(calls, flat[start + ns :]))
            try:
                pieces = probe._fast_core(*inputs)
            finally:
                _unpatch_draws(pd)
            touched.clear()
            touched.extend(
                i for i, ((m, n), (c, v)) in enumerate(zip(slots, clones))
                if m._buffers[n] is not c or c._version != v
            )  # fmt: skip
            return pieces, [slots[i][0]._buffers[slots[i][1]] for i in touched]

        class Step(nn.Module):
            def forward(self, *flat):
                return core(*flat)

        draws = [
            type(pd).integers(pd, n, h, s) if kind == "integers" else getattr(type(pd), kind)(pd, n, s)
            for kind, n, s, h in calls
        ]  # fmt: skip
        inputs = [y0, r0, k0, action] if tunable else [y0, r0, k0]
        flat = (*inputs, *(bufs[n] for bufs, n in self._buffers), *draws)
        program = torch.export.export(Step(), flat, strict=False)
        drawn = sorted(
            str(n.target) for n in program.graph.nodes
            if n.op == "call_function"
            and getattr(n.target, "__name__", "").split(".")[0].rstrip("_") in RANDOM_OPS
        )  # fmt: skip
        if drawn:
            raise Refused(
                f"compile_ahead: the step draws outside the env's Draws ({', '.join(drawn)}); "
                "step it eagerly"
            )
        path = self.directory / f"step_{len(self.kernels)}.pt2"
        with _eager_numerics(), warnings.catch_warnings():
            # torch 2.13's inductor deep-copies its graph, whose tree specs warn about their
            # own deprecated LeafSpec check: torch's business, not the user's
            warnings.filterwarnings("ignore", message=".*LeafSpec.*", category=FutureWarning)
            package = torch._inductor.aoti_compile_and_package(program, package_path=str(path))
        run = torch._inductor.aoti_load_package(package).loader.run
        self.compiles += 1
        d = self.draws
        draw_calls = [
            functools.partial(d.integers, n, h, s)
            if kind == "integers"
            else functools.partial(getattr(d, kind), n, s)
            for kind, n, s, h in calls
        ]
        outputs = [self._buffers[i] for i in touched]  # (buffer dict, name) the kernel returns
        return run, draw_calls, outputs, _unflattener(program.call_spec.out_spec), tunable


def compile_ahead(env, directory: str | Path | None = None):
    """Install the env's step compiled ahead of time (see the module's docstring); returns
    ``env``. ``directory``: where the packages go (a temporary directory by default). The
    first step after this traces and compiles."""
    plan = env._fast_plan() if hasattr(env, "_fast_plan") else None
    if plan is None:
        raise Refused(
            "compile_ahead: this env takes TorchRL's transform step (no fast chain: a "
            "detector, the oracle, a transform with an inverse path, or shortcuts off); "
            "only the fast step can be compiled"
        )
    env.__dict__["_compiled_core"] = CompiledCore(env, directory)
    return env


def uncompile(env):
    """The eager step again; returns ``env``."""
    env.__dict__.pop("_compiled_core", None)
    return env
