"""CiA 402 tables, controlword/statusword coding, EMCY reasons, RPDO/TPDO and unit encoding."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from iiwa_comanip.errors import ConfigError
from iiwa_comanip.hw import cia402
from iiwa_comanip.hw.cia402 import Command, Goal, State
from iiwa_comanip.hw.drives import (
    DriveConfig, decode_tpdo, encode_rpdo, nmt_frame, wheel_to_drive,
)
from iiwa_comanip.hw.emcy import describe, error_register_for

REAL_STATES = [s for s in State if s is not State.UNKNOWN]
# bits outside the state pattern: voltage enabled (4) only where the pattern ignores it,
# warning 7, remote 9, target reached 10, internal limit 11, mode bits 12, 13, manufacturer 14, 15
EXTRA_BITS = st.integers(0, 0xFFFF).map(lambda b: b & 0xFF80)


def test_controlword_values_are_the_cia402_patterns() -> None:
    assert int(Command.SHUTDOWN) == 0x06
    assert int(Command.SWITCH_ON) == 0x07
    assert int(Command.ENABLE_OPERATION) == 0x0F
    assert int(Command.QUICK_STOP) == 0x02
    assert int(Command.DISABLE_VOLTAGE) == 0x00
    assert int(Command.FAULT_RESET) == 0x80
    assert cia402.DISABLE_OPERATION == 0x07


@pytest.mark.parametrize("state", REAL_STATES, ids=lambda s: s.name)
def test_statusword_of_state_decodes_back(state: State) -> None:
    assert cia402.decode_statusword(cia402.STATUSWORD_OF_STATE[state]) is state
    assert cia402.state_of(cia402.STATUSWORD_OF_STATE[state]) is state


@given(state=st.sampled_from(REAL_STATES), extra=EXTRA_BITS)
def test_decoding_ignores_bits_outside_the_pattern(state: State, extra: int) -> None:
    sw = cia402.STATUSWORD_OF_STATE[state] | extra
    assert cia402.decode_statusword(sw) is state
    assert cia402.state_of(sw) is state


@given(st.integers(0, 0xFFFF))
def test_table_lookup_equals_pattern_scan(sw: int) -> None:
    assert cia402.state_of(sw) is cia402.decode_statusword(sw)


def test_decoding_patterns_are_disjoint() -> None:
    for sw in range(128):
        matches = [s for mask, value, s in cia402.STATUSWORD_DECODING if sw & mask == value]
        assert len(matches) <= 1, (hex(sw), matches)


@pytest.mark.parametrize("command", list(Command), ids=lambda c: c.name)
def test_every_command_decodes_from_its_controlword(command: Command) -> None:
    assert cia402.decode_command(int(command), 0) is command


def test_fault_reset_only_on_rising_edge() -> None:
    assert cia402.decode_command(0x80, 0x00) is Command.FAULT_RESET
    assert cia402.decode_command(0x80, 0x80) is None
    assert cia402.decode_command(0x8F, 0x0F) is Command.FAULT_RESET


# Numbered transitions of the CiA 402 diagram (command-driven ones).
NUMBERED = [
    (2, State.SWITCH_ON_DISABLED, 0x06, State.READY_TO_SWITCH_ON),
    (3, State.READY_TO_SWITCH_ON, 0x07, State.SWITCHED_ON),
    (4, State.SWITCHED_ON, 0x0F, State.OPERATION_ENABLED),
    (5, State.OPERATION_ENABLED, 0x07, State.SWITCHED_ON),
    (6, State.SWITCHED_ON, 0x06, State.READY_TO_SWITCH_ON),
    (7, State.READY_TO_SWITCH_ON, 0x02, State.SWITCH_ON_DISABLED),
    (8, State.OPERATION_ENABLED, 0x06, State.READY_TO_SWITCH_ON),
    (9, State.OPERATION_ENABLED, 0x00, State.SWITCH_ON_DISABLED),
    (10, State.SWITCHED_ON, 0x00, State.SWITCH_ON_DISABLED),
    (11, State.OPERATION_ENABLED, 0x02, State.QUICK_STOP_ACTIVE),
    (12, State.QUICK_STOP_ACTIVE, 0x00, State.SWITCH_ON_DISABLED),
    (15, State.FAULT, 0x80, State.SWITCH_ON_DISABLED),
    (16, State.QUICK_STOP_ACTIVE, 0x0F, State.OPERATION_ENABLED),
]


@pytest.mark.parametrize("number,before,controlword,after", NUMBERED, ids=[f"t{n[0]}" for n in NUMBERED])
def test_numbered_transitions(number: int, before: State, controlword: int, after: State) -> None:
    assert cia402.next_state(before, cia402.decode_command(controlword, 0)) is after


@pytest.mark.parametrize("state", [State.FAULT, State.FAULT_REACTION_ACTIVE], ids=lambda s: s.name)
def test_no_command_but_fault_reset_leaves_fault(state: State) -> None:
    for command in Command:
        if command is Command.FAULT_RESET and state is State.FAULT:
            continue
        assert cia402.next_state(state, command) is state


def _drive_model(state: State, controlword: int, previous: int) -> State:
    """A drive: command transitions plus the automatic ones (1, 12 at standstill, 14)."""
    if state is State.NOT_READY_TO_SWITCH_ON:
        return State.SWITCH_ON_DISABLED
    if state is State.FAULT_REACTION_ACTIVE:
        return State.FAULT
    new = cia402.next_state(state, cia402.decode_command(controlword, previous))
    if new is State.QUICK_STOP_ACTIVE and state is State.QUICK_STOP_ACTIVE:
        return State.SWITCH_ON_DISABLED    # quick stop option 2: standstill -> transition 12
    return new


def _walk(goal: Goal, state: State, max_steps: int = 6) -> list[State]:
    path = [state]
    previous = 0
    for _ in range(max_steps):
        if state in cia402.GOAL_STATES[goal]:
            break
        cw = cia402.controlword_toward(goal, state)
        state = _drive_model(state, cw, previous)
        previous = cw
        path.append(state)
    return path


@pytest.mark.parametrize("goal", list(Goal), ids=lambda g: g.name)
@pytest.mark.parametrize("state", REAL_STATES, ids=lambda s: s.name)
def test_table_reaches_goal_from_every_state(goal: Goal, state: State) -> None:
    path = _walk(goal, state)
    if goal is Goal.OPERATION_ENABLED and state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
        # never resets a fault by itself: stays in FAULT until an explicit fault reset
        assert path[-1] is State.FAULT
        after_reset = _drive_model(State.FAULT, int(Command.FAULT_RESET), 0)
        assert _walk(goal, after_reset)[-1] is State.OPERATION_ENABLED
    else:
        assert path[-1] in cia402.GOAL_STATES[goal], path
        assert len(path) <= 5


def test_enable_sequence_from_switch_on_disabled_is_06_07_0f() -> None:
    state, sent = State.SWITCH_ON_DISABLED, []
    while state is not State.OPERATION_ENABLED:
        cw = cia402.controlword_toward(Goal.OPERATION_ENABLED, state)
        sent.append(cw)
        state = cia402.next_state(state, cia402.decode_command(cw, 0))
    assert sent == [0x06, 0x07, 0x0F]


def test_controlword_by_state_matches_table() -> None:
    for goal, table in cia402.CONTROLWORD_TOWARD.items():
        assert set(table) == set(State)
        for state in State:
            assert cia402.CONTROLWORD_BY_STATE[goal][state] == int(table[state])


# ------------------------------------------------------------------ EMCY


@pytest.mark.parametrize("code,reason", [
    (0x2310, "continuous over-current"),
    (0x2311, "continuous over-current"),
    (0x3210, "DC link over-voltage"),
    (0x4310, "excess temperature drive"),
    (0x8130, "life guard error or heartbeat error"),
    (0x8250, "RPDO timeout"),
    (0x8611, "following error"),
    (0x7121, "motor blocked"),
    (0x5123, "device hardware"),
    (0xFF42, "device specific"),
    (0x0000, "error reset or no error"),
    (0xA000, "unknown error 0xA000"),
])
def test_emcy_reasons(code: int, reason: str) -> None:
    assert describe(code) == reason


def test_error_register_bits() -> None:
    assert error_register_for(0x2310) == 0x03     # generic + current
    assert error_register_for(0x3210) == 0x05     # generic + voltage
    assert error_register_for(0x4310) == 0x09     # generic + temperature
    assert error_register_for(0x8130) == 0x11     # generic + communication
    assert error_register_for(0) == 0


# ------------------------------------------------------------------ frames and units


def test_rpdo_encoding_is_little_endian_u16_i32() -> None:
    assert encode_rpdo(0x0F, 1000) == bytes.fromhex("0f00 e8030000")
    assert encode_rpdo(0x06, 0) == bytes.fromhex("0600 00000000")
    assert encode_rpdo(0x0F, -1000) == bytes.fromhex("0f00 18fcffff")
    assert encode_rpdo(0x80, 2**31 - 1) == bytes.fromhex("8000 ffffff7f")
    assert decode_tpdo(bytes.fromhex("3716 18fcffff")) == (0x1637, -1000)


def test_nmt_frames() -> None:
    assert nmt_frame(0x82, 3) == (0x000, b"\x82\x03")
    assert nmt_frame(0x01, 0) == (0x000, b"\x01\x00")


def test_unit_conversion_shipped_config() -> None:
    cfg = DriveConfig()
    assert cfg.units_per_rad_s == pytest.approx(24 * 4096 / (2 * math.pi))
    scale = cfg.units_per_rad_s
    assert wheel_to_drive(1.0, scale, 10**9) == 15646          # 15645.6 counts/s at the motor
    assert wheel_to_drive(1.0, -scale, 10**9) == -15646         # mirrored wheel
    assert wheel_to_drive(1e6, scale, 1000) == 1000
    assert wheel_to_drive(-1e6, scale, 1000) == -1000
    assert wheel_to_drive(float("nan"), scale, 1000) == 0
    rpm = DriveConfig(velocity_unit="rpm")
    assert rpm.units_per_rad_s == pytest.approx(24 * 60 / (2 * math.pi))
    assert cfg.accel_units(20.0) == round(20.0 * scale)


@given(st.floats(-40, 40, allow_nan=False))
def test_unit_round_trip_error_below_half_a_count(w: float) -> None:
    cfg = DriveConfig()
    scale = cfg.units_per_rad_s
    units = wheel_to_drive(w, scale, 2**31 - 1)
    assert abs(units / scale - w) <= 0.5 / scale + 1e-12


@pytest.mark.parametrize("kwargs,key", [
    ({"node_ids": (1, 2, 3)}, "drives.node_ids"),
    ({"node_ids": (1, 1, 2, 3)}, "drives.node_ids"),
    ({"direction": (1, 0, 1, 1)}, "drives.direction"),
    ({"velocity_unit": "furlongs"}, "drives.velocity_unit"),
    ({"bitrate": 123}, "drives.bitrate"),
    ({"gear_ratio": -1.0}, "drives.gear_ratio"),
    ({"master_node_id": 1}, "drives.master_node_id"),
    ({"drive_heartbeat_timeout_s": 0.01}, "drives.drive_heartbeat_timeout_s"),
    ({"rpdo_timeout_s": 0.001}, "drives.rpdo_timeout_s"),
])
def test_config_validation_names_the_key(kwargs: dict, key: str) -> None:
    with pytest.raises(ConfigError) as info:
        DriveConfig(**kwargs)
    assert info.value.key == key


def test_config_from_mapping_rejects_unknown_keys() -> None:
    with pytest.raises(ConfigError) as info:
        DriveConfig.from_mapping({"gear": 3}, "robot.toml")
    assert info.value.file == "robot.toml" and info.value.key == "drives.gear"
    assert DriveConfig.from_mapping({"node_ids": [5, 6, 7, 8]}).node_ids == (5, 6, 7, 8)


def test_config_from_the_can_section_of_runtime_config() -> None:
    from types import SimpleNamespace

    section = SimpleNamespace(node_ids=(1, 2, 3, 4), directions=(1, -1, -1, 1), gear_ratio=20.0,
                              encoder_counts_per_rev=4096, velocity_unit="rpm", bitrate=1_000_000,
                              heartbeat_period_ms=100, consumer_timeout_ms=300, rpdo_timeout_ms=50,
                              profile_accel_rad_s2=20.0, profile_decel_rad_s2=20.0,
                              quick_stop_decel_rad_s2=40.0, bus_load_limit=0.5)
    cfg = DriveConfig.from_can_section(section, 200.0)
    assert cfg.master_heartbeat_period_s == 0.1 and cfg.master_heartbeat_timeout_s == 0.3
    assert cfg.rpdo_timeout_s == 0.05 and cfg.max_bus_load == 0.5 and cfg.velocity_unit == "rpm"
