"""``IIWA_COMANIP_CAN_TIMEOUT_SCALE``: stretches only the master's blocking CAN timeouts (HIL under qemu)."""

from __future__ import annotations

import pytest

from iiwa_comanip.errors import ConfigError
from iiwa_comanip.hw.drives import DriveConfig
from iiwa_comanip.runtime.hardware import CAN_TIMEOUT_SCALE_ENV, blocking_timeout_overrides, drive_config
from iiwa_comanip.runtime.config import load_config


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
