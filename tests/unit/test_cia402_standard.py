"""CiA 402 statusword and controlword coding against the standard's tables, written here as literals.

The oracle is CiA 402 / IEC 61800-7-201 itself: the "state coding" table of the statusword
(object 0x6041) and the "device control commands" table of the controlword (object 0x6040),
copied below as the bit patterns the standard prints (``x`` = any value). Nothing here is
imported from ``hw/cia402.py``'s tables: a wrong mask or value there fails these tests.
"""

from __future__ import annotations

import pytest

from iiwa_comanip.hw import cia402
from iiwa_comanip.hw.cia402 import Command, Goal, State

# Statusword state coding, bits 15..0 (the standard's table; only bits 6, 5, 3, 2, 1, 0 count).
STATE_CODING = {
    State.NOT_READY_TO_SWITCH_ON: "xxxx xxxx x0xx 0000",
    State.SWITCH_ON_DISABLED:     "xxxx xxxx x1xx 0000",
    State.READY_TO_SWITCH_ON:     "xxxx xxxx x01x 0001",
    State.SWITCHED_ON:            "xxxx xxxx x01x 0011",
    State.OPERATION_ENABLED:      "xxxx xxxx x01x 0111",
    State.QUICK_STOP_ACTIVE:      "xxxx xxxx x00x 0111",
    State.FAULT_REACTION_ACTIVE:  "xxxx xxxx x0xx 1111",
    State.FAULT:                  "xxxx xxxx x0xx 1000",
}

# Controlword device control commands, bits 7 (fault reset), 3 (enable operation), 2 (quick stop),
# 1 (enable voltage), 0 (switch on); fault reset acts on the 0 -> 1 edge of bit 7.
COMMAND_CODING = {
    Command.SHUTDOWN:         "0 x 1 1 0",
    Command.SWITCH_ON:        "0 0 1 1 1",    # also "disable operation" (transition 5)
    Command.ENABLE_OPERATION: "0 1 1 1 1",    # also "switch on + enable operation"
    Command.DISABLE_VOLTAGE:  "0 x x 0 x",
    Command.QUICK_STOP:       "0 x 0 1 x",
}
COMMAND_BITS = (7, 3, 2, 1, 0)

# The controlword values a master writes for each command (the usual, all-other-bits-zero values).
CONTROLWORD = {"shutdown": 0x0006, "switch on": 0x0007, "enable operation": 0x000F,
               "disable voltage": 0x0000, "quick stop": 0x0002, "fault reset": 0x0080}

# Statuswords read from real drives (drive manuals, with the remote / target-reached / voltage
# bits a drive sets around the state pattern) and the state the standard gives them.
EXAMPLE_STATUSWORDS = [
    (0x0000, State.NOT_READY_TO_SWITCH_ON), (0x0250, State.SWITCH_ON_DISABLED),
    (0x0270, State.SWITCH_ON_DISABLED), (0x0231, State.READY_TO_SWITCH_ON), (0x0233, State.SWITCHED_ON),
    (0x0237, State.OPERATION_ENABLED), (0x0637, State.OPERATION_ENABLED), (0x1637, State.OPERATION_ENABLED),
    (0x0217, State.QUICK_STOP_ACTIVE), (0x021F, State.FAULT_REACTION_ACTIVE), (0x0218, State.FAULT),
    (0x0238, State.FAULT), (0x0208, State.FAULT), (0x0223, State.SWITCHED_ON),
]


def _pattern(text: str, bits: tuple[int, ...]) -> tuple[int, int]:
    """``(mask, value)`` of a pattern like ``"x01x 0111"`` over ``bits`` (most significant first)."""
    chars = text.replace(" ", "")
    assert len(chars) == len(bits), text
    mask = value = 0
    for bit, c in zip(bits, chars):
        if c != "x":
            mask |= 1 << bit
            value |= int(c) << bit
    return mask, value


STATE_PATTERNS = {s: _pattern(t, tuple(range(15, -1, -1))) for s, t in STATE_CODING.items()}
COMMAND_PATTERNS = {c: _pattern(t, COMMAND_BITS) for c, t in COMMAND_CODING.items()}


def _standard_state(statusword: int) -> State:
    matches = [s for s, (mask, value) in STATE_PATTERNS.items() if statusword & mask == value]
    assert len(matches) <= 1, (hex(statusword), matches)
    return matches[0] if matches else State.UNKNOWN


def test_the_literal_patterns_are_the_standards() -> None:
    """The parser reads the tables as printed (a typo in a literal would show here)."""
    assert STATE_PATTERNS[State.OPERATION_ENABLED] == (0x006F, 0x0027)
    assert STATE_PATTERNS[State.SWITCH_ON_DISABLED] == (0x004F, 0x0040)
    assert COMMAND_PATTERNS[Command.SHUTDOWN] == (0x0087, 0x0006)
    assert COMMAND_PATTERNS[Command.DISABLE_VOLTAGE] == (0x0082, 0x0000)


def test_every_statusword_decodes_as_the_standard_says() -> None:
    for sw in range(0x10000):
        expected = _standard_state(sw)
        assert cia402.decode_statusword(sw) is expected, hex(sw)
        assert cia402.state_of(sw) is expected, hex(sw)


@pytest.mark.parametrize("statusword,state", EXAMPLE_STATUSWORDS, ids=[f"0x{s:04X}" for s, _ in EXAMPLE_STATUSWORDS])
def test_statuswords_of_real_drives(statusword: int, state: State) -> None:
    assert _standard_state(statusword) is state
    assert cia402.state_of(statusword) is state


@pytest.mark.parametrize("state", list(STATE_CODING), ids=lambda s: s.name)
def test_the_mock_drives_report_a_statusword_of_their_state(state: State) -> None:
    """What the emulated drives put in TPDO1 for each state is that state by the standard's table."""
    assert _standard_state(cia402.STATUSWORD_OF_STATE[state]) is state


def test_controlword_values() -> None:
    assert int(Command.SHUTDOWN) == CONTROLWORD["shutdown"]
    assert int(Command.SWITCH_ON) == CONTROLWORD["switch on"]
    assert int(Command.ENABLE_OPERATION) == CONTROLWORD["enable operation"]
    assert int(Command.DISABLE_VOLTAGE) == CONTROLWORD["disable voltage"]
    assert int(Command.QUICK_STOP) == CONTROLWORD["quick stop"]
    assert int(Command.FAULT_RESET) == CONTROLWORD["fault reset"]
    for name, cw in CONTROLWORD.items():
        if name != "fault reset":
            command = next(c for c, (mask, value) in COMMAND_PATTERNS.items() if cw & mask == value)
            assert command.name.lower().replace("_", " ") == name


def test_every_controlword_decodes_as_the_standard_says() -> None:
    """Bits 4-6 and 8-15 are mode specific: any value; bit 7 clear (fault reset is an edge)."""
    for cw in range(0x10000):
        if cw & 0x80:
            continue
        matches = {c for c, (mask, value) in COMMAND_PATTERNS.items() if cw & mask == value}
        assert len(matches) == 1, (hex(cw), matches)     # the standard's commands cover every word
        assert cia402.decode_command(cw, 0) is matches.pop(), hex(cw)


def test_fault_reset_is_the_rising_edge_of_bit_7() -> None:
    for low in (0x00, 0x06, 0x0F):
        assert cia402.decode_command(0x80 | low, low) is Command.FAULT_RESET
        assert cia402.decode_command(0x80 | low, 0x80 | low) is None     # held: no command


# What a master sends, state by state, to bring a drive to OPERATION ENABLED (the transitions of
# the standard's state diagram it takes), and to stop it.
TOWARD_ENABLED = {
    State.SWITCH_ON_DISABLED: 0x0006,     # transition 2 (shutdown)
    State.READY_TO_SWITCH_ON: 0x0007,     # 3 (switch on)
    State.SWITCHED_ON: 0x000F,            # 4 (enable operation)
    State.OPERATION_ENABLED: 0x000F,      # stay
    State.QUICK_STOP_ACTIVE: 0x0000,      # 12 (disable voltage), then 2, 3, 4
    State.FAULT: 0x0000,                  # a fault is reset only on request (0x0080)
}
TOWARD_DISABLED = {
    State.OPERATION_ENABLED: 0x0006,      # 8 (shutdown: the drive ramps down)
    State.SWITCHED_ON: 0x0006,            # 6
    State.QUICK_STOP_ACTIVE: 0x0000,      # 12
}


@pytest.mark.parametrize("state,controlword", TOWARD_ENABLED.items(), ids=lambda v: getattr(v, "name", hex(v)))
def test_master_controlwords_toward_operation_enabled(state: State, controlword: int) -> None:
    assert cia402.controlword_toward(Goal.OPERATION_ENABLED, state) == controlword


@pytest.mark.parametrize("state,controlword", TOWARD_DISABLED.items(), ids=lambda v: getattr(v, "name", hex(v)))
def test_master_controlwords_toward_disabled(state: State, controlword: int) -> None:
    assert cia402.controlword_toward(Goal.DISABLED, state) == controlword


def test_master_quick_stop_is_0x0002_in_every_state() -> None:
    assert {cia402.controlword_toward(Goal.QUICK_STOP, s) for s in State} == {0x0002}
