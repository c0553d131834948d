"""``IIWA_COMANIP_TIMEOUT_SCALE`` (and its older names): one factor for machine-speed timeouts; in the
daemon it stretches only the master's blocking CAN timeouts (HIL under qemu)."""

from __future__ import annotations

import pytest

from iiwa_comanip.errors import ConfigError
from iiwa_comanip.hw.drives import DriveConfig
from iiwa_comanip.runtime.hardware import CAN_TIMEOUT_SCALE_ENV, blocking_timeout_overrides, drive_config
from iiwa_comanip.runtime.config import load_config
from iiwa_comanip.timescale import LEGACY_ENVS, TIMEOUT_SCALE_ENV, scale_source, scaled, timeout_scale


def test_unset_or_empty_changes_nothing():
    assert blocking_timeout_overrides({}) == {}
    assert blocking_timeout_overrides({CAN_TIMEOUT_SCALE_ENV: ""}) == {}


def test_scales_the_blocking_timeouts_and_nothing_else():
    base = DriveConfig()
    over = blocking_timeout_overrides({CAN_TIMEOUT_SCALE_ENV: "20"})
    assert over == {"bootup_timeout_s": 20 * base.bootup_timeout_s, "sdo_timeout_s": 20 * base.sdo_timeout_s,
                    "transition_timeout_s": 20 * base.transition_timeout_s, "stop_timeout_s": 20 * base.stop_timeout_s}
    config = load_config(None)
    plain, stretched = drive_config(config), drive_config(config, **over)
    assert stretched.sdo_timeout_s == 10.0 and stretched.transition_timeout_s == 10.0
    # the drives' communication timeouts (safety) still come from [can] alone
    for key in ("rpdo_timeout_s", "tpdo_timeout_s", "master_heartbeat_timeout_s", "drive_heartbeat_timeout_s",
                "master_heartbeat_period_s", "cycle_hz"):
        assert getattr(stretched, key) == getattr(plain, key), key


@pytest.mark.parametrize("text", ["0.5", "fast", "nan", "inf", "1e6"])
def test_bad_values_name_the_variable(text):
    with pytest.raises(ConfigError) as info:
        blocking_timeout_overrides({CAN_TIMEOUT_SCALE_ENV: text})
    assert CAN_TIMEOUT_SCALE_ENV in str(info.value) and repr(text) in str(info.value)


def test_one_factor_new_name_first_then_the_old_names():
    assert timeout_scale({}) == 1.0 and scaled(2.5, {}) == 2.5
    assert LEGACY_ENVS == ("IIWA_HIL_TIME_SCALE", CAN_TIMEOUT_SCALE_ENV)
    env = {TIMEOUT_SCALE_ENV: "3", "IIWA_HIL_TIME_SCALE": "20", CAN_TIMEOUT_SCALE_ENV: "7"}
    assert scale_source(env) == (TIMEOUT_SCALE_ENV, 3.0) and scaled(2.0, env) == 6.0
    env[TIMEOUT_SCALE_ENV] = ""
    assert scale_source(env) == ("IIWA_HIL_TIME_SCALE", 20.0)
    del env["IIWA_HIL_TIME_SCALE"]
    assert scale_source(env) == (CAN_TIMEOUT_SCALE_ENV, 7.0)
    base = DriveConfig()
    assert blocking_timeout_overrides({TIMEOUT_SCALE_ENV: "2"})["sdo_timeout_s"] == 2 * base.sdo_timeout_s


@pytest.mark.parametrize("name", [TIMEOUT_SCALE_ENV, *LEGACY_ENVS])
def test_bad_values_of_any_name_are_refused_naming_it(name):
    with pytest.raises(ConfigError) as info:
        timeout_scale({name: "0.9"})
    assert name in str(info.value) and "'0.9'" in str(info.value)


def test_the_mock_daemons_relaxed_limits_scale_with_the_factor(monkeypatch):
    from iiwa_comanip.sim.mock_hardware import MOCK_ARM_SAMPLE_MAX_AGE_S, MOCK_OVERRUN_STREAK, relax_for_mock

    config = load_config(None)
    monkeypatch.delenv(TIMEOUT_SCALE_ENV, raising=False)
    for name in LEGACY_ENVS:
        monkeypatch.delenv(name, raising=False)
    plain = relax_for_mock(config).safety
    assert (plain.arm_sample_max_age_s, plain.overrun_streak) == (MOCK_ARM_SAMPLE_MAX_AGE_S, MOCK_OVERRUN_STREAK)
    monkeypatch.setenv(TIMEOUT_SCALE_ENV, "3")
    slow = relax_for_mock(config).safety
    assert slow.arm_sample_max_age_s == pytest.approx(3 * MOCK_ARM_SAMPLE_MAX_AGE_S)
    assert slow.overrun_streak == 3 * MOCK_OVERRUN_STREAK
    assert config.safety.arm_sample_max_age_s < MOCK_ARM_SAMPLE_MAX_AGE_S       # the robot's own limit untouched
