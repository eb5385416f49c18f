"""``detector.response=isolate``: the decision on scripted residuals, the response per
hypothesis in closed loop, the isolation KPI and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from cps_bench.config.schema import load
from cps_bench.controllers.assembly import make_env
from cps_bench.envs.isolation import ACTUATOR, SENSOR, UNDECIDED, isolate_step, isolation_state
from cps_bench.evaluation.kpi_detection import isolation_kpis
from cps_bench.runner.cli import precheck
from tests.envs.test_stealthy import GIVEN, NOMINAL, _rollout

STEPS, LEVEL = 10, 0.8


def _decide(z_rows: list[list[float]], alarm_rows: list[list[bool]]) -> list[list[int]]:
    st = isolation_state(len(z_rows))
    z, alarm = torch.tensor(z_rows).T, torch.tensor(alarm_rows).T
    return torch.stack(
        [isolate_step(st, z[k], alarm[k], steps=STEPS, level=LEVEL) for k in range(len(z))], -1
    ).tolist()


def test_the_decision_on_scripted_residuals():
    """By hand: a jump the shadow observer absorbs (``0.475^n``) is the sensor; a lasting
    innovation (1.5, -1.2) the actuator; a zero-mean one the sensor; undecided for the
    first ``STEPS - 1`` steps of the alarm, and again after it clears."""
    n = 14
    jump = [6.0 * 0.475**k for k in range(n)]
    lasting = [1.5] * n
    negative = [-1.2] * n
    white = [(-1.0) ** k * 1.5 for k in range(n)]
    on = [True] * 12 + [False] * 2
    hyp = _decide([jump, lasting, negative, white], [on] * 4)
    for row, want in zip(hyp, (SENSOR, ACTUATOR, ACTUATOR, SENSOR)):
        assert row[: STEPS - 1] == [UNDECIDED] * (STEPS - 1)
        assert row[STEPS - 1 : 12] == [want] * (12 - STEPS + 1)
        assert row[12:] == [UNDECIDED] * 2
    # a large jump leaves more than the level but a small part of its peak (0.9 of 100)
    big = [100.0 * 0.475**k for k in range(n)]
    assert _decide([big], [on])[0][STEPS - 1] == SENSOR
    # the mean over the second half (steps 6..10 of the alarm): 0.75 is below the level
    assert _decide([[0.75] * n], [on])[0][STEPS - 1] == SENSOR
    # a new alarm decides afresh
    again = [True] * 10 + [False] + [True] * 10
    z = [1.5] * 11 + [0.0] * 10
    row = _decide([z], [again])[0]
    assert row[9] == ACTUATOR and row[10] == UNDECIDED and row[20] == SENSOR


@pytest.mark.parametrize(("target", "truth"), [("sensor", SENSOR), ("actuator", ACTUATOR)])
def test_the_response_follows_the_hypothesis(target, truth):
    """On the nominal plant a bias alarms; the decision names its channel; the controller
    sees the estimate for a sensor attack and the measurement for an input attack."""
    over = [*NOMINAL, *GIVEN, "detector=cusum", "detector.response=isolate", "attack=fdi",
            f"attack.target={target}", "attack.bias=1.0"]  # fmt: skip
    nxt = _rollout(over)
    hyp, alarm = nxt["detector", "hypothesis"], nxt["detector", "alarm"]
    active = nxt["attack", "active"]
    assert alarm[active].any()
    k = isolation_kpis(hyp.numpy(), active.numpy(), truth)
    assert k["iso_decided"] == 1.0 and k["iso_acc"] == 1.0
    decided = alarm & (hyp == truth)
    raw, seen, y_hat = nxt["detector", "y_raw"], nxt["y_meas"], nxt["detector", "y_hat"]
    want = y_hat if truth == SENSOR else raw
    torch.testing.assert_close(seen[decided], want[decided])


def test_specs_with_the_hypothesis():
    over = ["detector=cusum", "detector.response=isolate", *GIVEN, "controller=pid"]
    check_env_specs(make_env(load(over), 3))


def test_isolation_kpis_by_hand():
    attack = np.zeros((3, 6), bool)
    attack[:, 2:5] = True
    hyp = np.zeros((3, 6), int)
    hyp[0, 3:] = 2  # decided actuator inside the window
    hyp[1, 5] = 1  # decided after the window: not counted
    hyp[2, 2:4] = 1
    k = isolation_kpis(hyp, attack, truth=2)
    assert math.isclose(k["iso_decided"], 2 / 3) and k["iso_acc"] == 0.5
    assert math.isnan(isolation_kpis(np.zeros((1, 6)), attack[:1], 1)["iso_acc"])


@pytest.mark.parametrize(
    "args, key, message",
    [
        (["detector.response=isolate"], "detector.response", "needs a detector"),
        (["detector=cusum", "detector.response=isolate", "detector.isolate_steps=1"],
         "detector.isolate_steps", ">= 2"),
        (["detector=cusum", "detector.response=isolate", "detector.isolate_level=0"],
         "detector.isolate_level", "> 0"),
    ],
)  # fmt: skip
def test_bad_input_is_one_line_naming_the_key(args, key, message):
    err = precheck(args, store=False)
    assert err is not None and "\n" not in err
    assert err.startswith(f"{key}=") and message in err


@pytest.mark.parametrize(
    ("scenario", "truth"),
    [("fdi", SENSOR), pytest.param("fdi_act", ACTUATOR, marks=pytest.mark.slow)],
)
def test_isolation_kpis_in_the_scenario_row(scenario, truth):
    """An evaluated scenario's row carries ``iso_decided``/``iso_acc`` of its own recorded
    hypotheses against the channel the scenario attacks; ``none`` and a run without the
    isolating response carry NaN."""
    from cps_bench.config.scenarios import scenario_config
    from cps_bench.evaluation.evaluate import CSV_COLUMNS, attacked_channel, run_scenario
    from cps_bench.evaluation.kpi_detection import ISOLATION_KEYS

    over = [*NOMINAL, *GIVEN, "detector=cusum", "detector.response=isolate", "eval.episodes=4"]
    cfg = load(over)
    assert attacked_channel(scenario_config(cfg, scenario)) == truth
    assert set(ISOLATION_KEYS) <= set(CSV_COLUMNS)
    res = run_scenario(cfg, scenario, policy=None, norm_state=None, seed=3)
    want = isolation_kpis(res.arrays["hypothesis"], res.arrays["attack"] > 0, truth)
    assert {k: res.detection[k] for k in ISOLATION_KEYS} == want
    assert res.detection["iso_decided"] > 0
    none = run_scenario(cfg, "none", policy=None, norm_state=None, seed=3)
    assert all(math.isnan(none.detection[k]) for k in ISOLATION_KEYS)
    model = load([*over[:-2], "detector.response=model", "eval.episodes=4"])
    other = run_scenario(model, scenario, policy=None, norm_state=None, seed=3)
    assert all(math.isnan(other.detection[k]) for k in ISOLATION_KEYS)
