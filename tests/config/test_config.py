from __future__ import annotations

import pickle

import pytest

from cps_bench.config.schema import ConfigError, load

BAD = [
    (["plant.Ts=0"], "plant.Ts"),
    (["plant.Ts=-0.1"], "plant.Ts"),
    (["plant.tau_std=1.95"], "plant.tau_mean"),
    (["plant.tau_mean=0.5", "plant.tau_std=0.4"], "plant.tau_mean"),
    (["plant.u_min=10", "plant.u_max=10"], "plant.u_min"),
    (["plant.tau_schedule=random"], "plant.tau_schedule"),
    (["channel.p_drop=1.5"], "channel.p_drop"),
    (["channel.p_drop=-0.1"], "channel.p_drop"),
    (["channel.max_delay=-1"], "channel.max_delay"),
    (["attack.start=0.7", "attack.end=0.5"], "attack.start"),
    (["attack.start=0.5", "attack.end=0.5"], "attack.start"),
    (["attack.end=1.5"], "attack.end"),
    (["attack.start=-0.1"], "attack.start"),
    (["attack.target=network"], "attack.target"),
    (["episode.steps=2"], "episode.steps"),
    (["train.attacks=[none,jam]"], "train.attacks"),
    (["eval.scenarios=[]"], "eval.scenarios"),
    (["seed=-1"], "seed"),
    (["controller=mpc", "controller.nu=30"], "controller.nu"),
    (["controller=mpc", "controller.ny=0"], "controller.ny"),
    (["controller=mpc", "controller.w_min=[200,0.01]"], "controller.w_min"),
    (["controller=mpc", "controller.w_init=[1000,0.1]"], "controller.w_init"),
    (["controller.gains_min=[5,0,0]", "controller.gains_max=[1,10,2]"], "controller.gains_min"),
    (["controller.gains_init=[20,0.5,0.05]"], "controller.gains_init"),
    (["controller.action_scale=[0.1,0.1]"], "controller.action_scale"),
    (["reward.e_max=0"], "reward.e_max"),
]


@pytest.mark.parametrize("overrides,key", BAD)
def test_bad_values_name_the_key(overrides, key):
    with pytest.raises(ConfigError) as exc:
        load(overrides)
    msg = str(exc.value)
    assert msg.startswith(f"{key}=") and "\n" not in msg
    assert exc.value.key == key


def test_defaults_follow_spec():
    cfg = load([])
    assert (cfg.plant.Ts, cfg.plant.K, cfg.plant.tau_mean, cfg.plant.tau_std) == (
        0.1,
        1.5,
        2.0,
        0.5,
    )
    assert (cfg.plant.u_min, cfg.plant.u_max) == (0.0, 10.0)
    assert (cfg.channel.noise_std, cfg.channel.p_drop, cfg.channel.max_delay) == (0.01, 0.05, 2)
    assert (cfg.channel.drift_start, cfg.channel.drift_rate) == (0.3, 2e-4)
    assert (
        cfg.attack.start,
        cfg.attack.end,
        cfg.attack.rate,
        cfg.attack.gain,
        cfg.attack.bias,
    ) == (0.5, 0.7, 0.1, 20.0, 0.5)
    assert cfg.episode.steps == 300
    assert cfg.controller.gains_init == [1.0, 0.5, 0.05]
    assert cfg.train.attacks == ["none", "drift", "noise", "dos", "fdi"]
    mpc = load(["controller=mpc"]).controller
    assert (mpc.ny, mpc.nu, mpc.w_init, mpc.action_scale) == (20, 5, [1.0, 0.1], [1.0, 0.1])


def test_unknown_key_and_option_fail_at_compose():
    from hydra.errors import ConfigCompositionException, MissingConfigException

    with pytest.raises(ConfigCompositionException):
        load(["plant.Tss=0.1"])
    with pytest.raises(MissingConfigException):
        load(["channel=wifi"])
    with pytest.raises(ConfigCompositionException):
        load(["plant.Ts=fast"])


def test_a_config_survives_pickling():
    """A sweep's launcher pickles each job's config: the attack and disturbance schemas
    built from the registries are found again by name (``cps_bench.config.schema.__getattr__``)."""
    cfg = load(["attack.rate=0.3"])
    back = pickle.loads(pickle.dumps(cfg))
    assert type(back.attack).__name__ == "RegisteredAttackConfig"
    assert type(back.disturbance).__name__ == "RegisteredDisturbanceConfig"
    assert back.attack.rate == 0.3 and back == cfg
