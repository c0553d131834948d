"""CiA 402 (IEC 61800-7-201) power drive state machine, as tables.

Three tables, shared by the master (:mod:`iiwa_comanip.hw.drives`) and the emulated
drives (:mod:`iiwa_comanip.hw.mock_drives`):

* :data:`STATUSWORD_DECODING` — statusword (object 0x6041) bit pattern -> :class:`State`
  (CiA 402 table "state coding": ``state = s`` iff ``statusword & mask == value``);
* :data:`CONTROLWORD_TOWARD` — master side: for a :class:`Goal` and the drive's present
  state, the controlword (object 0x6040) that moves it one transition toward the goal;
* :data:`TRANSITIONS` — drive side: (state, :class:`Command`) -> next state, the numbered
  transitions 2..16 of the CiA 402 state diagram (1, 12-after-stop, 13 and 14 are internal
  to the drive and happen in :mod:`iiwa_comanip.hw.mock_drives`).

Controlword commands (bits 7, 3, 2, 1, 0 = fault reset, enable operation, quick stop
(active low), enable voltage, switch on)::

    SHUTDOWN          0x0006   transitions 2, 6, 8
    SWITCH_ON         0x0007   transition 3 (and DISABLE_OPERATION, transition 5)
    ENABLE_OPERATION  0x000F   transitions 4, 16
    DISABLE_VOLTAGE   0x0000   transitions 7, 9, 10, 12
    QUICK_STOP        0x0002   transitions 7, 10, 11
    FAULT_RESET       0x0080   transition 15 (on the rising edge of bit 7)

The timeouts the master waits for each step have names (:class:`Timeouts`); they come from
the drive configuration.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Final


class State(enum.IntEnum):
    """The eight CiA 402 states plus ``UNKNOWN`` (statusword never received or undecodable)."""

    UNKNOWN = 0
    NOT_READY_TO_SWITCH_ON = 1
    SWITCH_ON_DISABLED = 2
    READY_TO_SWITCH_ON = 3
    SWITCHED_ON = 4
    OPERATION_ENABLED = 5
    QUICK_STOP_ACTIVE = 6
    FAULT_REACTION_ACTIVE = 7
    FAULT = 8

    @property
    def label(self) -> str:
        """Human-readable name as written in CiA 402 (``"OPERATION ENABLED"``)."""
        return self.name.replace("_", " ")


class Command(enum.IntEnum):
    """Device control commands; the value is the controlword the master sends for it."""

    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    ENABLE_OPERATION = 0x000F
    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    FAULT_RESET = 0x0080


#: ``DISABLE_OPERATION`` is the same bit pattern as ``SWITCH_ON`` (transition 5).
DISABLE_OPERATION: Final[int] = int(Command.SWITCH_ON)

# Statusword bits (CiA 402 object 0x6041).
SW_READY_TO_SWITCH_ON: Final = 1 << 0
SW_SWITCHED_ON: Final = 1 << 1
SW_OPERATION_ENABLED: Final = 1 << 2
SW_FAULT: Final = 1 << 3
SW_VOLTAGE_ENABLED: Final = 1 << 4
SW_QUICK_STOP: Final = 1 << 5          # active low: 0 = quick stop in progress
SW_SWITCH_ON_DISABLED: Final = 1 << 6
SW_WARNING: Final = 1 << 7
SW_REMOTE: Final = 1 << 9
SW_TARGET_REACHED: Final = 1 << 10
SW_SPEED_ZERO: Final = 1 << 12         # profile velocity mode: speed is 0

CW_FAULT_RESET_BIT: Final = 1 << 7

#: (mask, value, state): ``state`` iff ``statusword & mask == value`` (CiA 402 table 30).
STATUSWORD_DECODING: Final[tuple[tuple[int, int, State], ...]] = (
    (0x004F, 0x0000, State.NOT_READY_TO_SWITCH_ON),   # x0xx 0000
    (0x004F, 0x0040, State.SWITCH_ON_DISABLED),       # x1xx 0000
    (0x006F, 0x0021, State.READY_TO_SWITCH_ON),       # x01x 0001
    (0x006F, 0x0023, State.SWITCHED_ON),              # x01x 0011
    (0x006F, 0x0027, State.OPERATION_ENABLED),        # x01x 0111
    (0x006F, 0x0007, State.QUICK_STOP_ACTIVE),        # x00x 0111
    (0x004F, 0x000F, State.FAULT_REACTION_ACTIVE),    # x0xx 1111
    (0x004F, 0x0008, State.FAULT),                    # x0xx 1000
)

#: The statusword a drive reports in each state (bits 0-6; the mock adds remote, target
#: reached and speed-zero bits). Inverse of :data:`STATUSWORD_DECODING`.
STATUSWORD_OF_STATE: Final[dict[State, int]] = {
    State.NOT_READY_TO_SWITCH_ON: 0x0000,
    State.SWITCH_ON_DISABLED: 0x0040,
    State.READY_TO_SWITCH_ON: 0x0031,
    State.SWITCHED_ON: 0x0033,
    State.OPERATION_ENABLED: 0x0037,
    State.QUICK_STOP_ACTIVE: 0x0017,
    State.FAULT_REACTION_ACTIVE: 0x001F,
    State.FAULT: 0x0018,
}


def decode_statusword(statusword: int) -> State:
    """The CiA 402 state a statusword reports (``UNKNOWN`` if no pattern matches)."""
    for mask, value, state in STATUSWORD_DECODING:
        if statusword & mask == value:
            return state
    return State.UNKNOWN


#: Lookup table over the 7 state bits (0, 1, 2, 3, 5, 6 matter): statusword & 0x7F -> State.
#: Used on the hot path instead of scanning :data:`STATUSWORD_DECODING`.
STATE_BY_LOW_BITS: Final[tuple[State, ...]] = tuple(decode_statusword(b) for b in range(128))


def state_of(statusword: int) -> State:
    """Same as :func:`decode_statusword`, by table lookup (hot path)."""
    return STATE_BY_LOW_BITS[statusword & 0x7F]


# ----------------------------------------------------------------------------- master side


class Goal(enum.Enum):
    """Where the master wants a drive to be."""

    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP = "quick stop"
    DISABLED = "disabled"


#: States in which a goal counts as reached.
GOAL_STATES: Final[dict[Goal, frozenset[State]]] = {
    Goal.OPERATION_ENABLED: frozenset({State.OPERATION_ENABLED}),
    # Quick stop is done when the drive stands in QUICK STOP ACTIVE (option codes 5-8) or has
    # fallen through to SWITCH ON DISABLED (option codes 1-3); any non-enabled state stops the wheel.
    Goal.QUICK_STOP: frozenset({State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED,
                                State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.FAULT,
                                State.NOT_READY_TO_SWITCH_ON}),
    Goal.DISABLED: frozenset({State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON, State.FAULT,
                              State.NOT_READY_TO_SWITCH_ON}),
}

_C = Command
#: goal -> present state -> controlword that makes the next transition toward the goal.
#: A fault is never reset on the way to OPERATION ENABLED: that takes an explicit
#: ``fault_reset`` (:data:`Command.FAULT_RESET`), so a latched fault stays latched.
CONTROLWORD_TOWARD: Final[dict[Goal, dict[State, Command]]] = {
    Goal.OPERATION_ENABLED: {
        State.UNKNOWN: _C.DISABLE_VOLTAGE,                 # wait for a statusword
        State.NOT_READY_TO_SWITCH_ON: _C.DISABLE_VOLTAGE,  # wait for transition 1
        State.SWITCH_ON_DISABLED: _C.SHUTDOWN,             # 2
        State.READY_TO_SWITCH_ON: _C.SWITCH_ON,            # 3
        State.SWITCHED_ON: _C.ENABLE_OPERATION,            # 4
        State.OPERATION_ENABLED: _C.ENABLE_OPERATION,      # hold
        State.QUICK_STOP_ACTIVE: _C.DISABLE_VOLTAGE,       # 12, then 2, 3, 4
        State.FAULT_REACTION_ACTIVE: _C.DISABLE_VOLTAGE,   # wait for transition 14
        State.FAULT: _C.DISABLE_VOLTAGE,                   # stay: needs fault_reset()
    },
    Goal.QUICK_STOP: {s: _C.QUICK_STOP for s in State},    # 11 (then 12 by the drive), 7, 10; hold
    Goal.DISABLED: {
        State.UNKNOWN: _C.DISABLE_VOLTAGE,
        State.NOT_READY_TO_SWITCH_ON: _C.DISABLE_VOLTAGE,
        State.SWITCH_ON_DISABLED: _C.DISABLE_VOLTAGE,      # hold
        State.READY_TO_SWITCH_ON: _C.SHUTDOWN,             # hold
        State.SWITCHED_ON: _C.SHUTDOWN,                    # 6
        State.OPERATION_ENABLED: _C.SHUTDOWN,              # 8 (drive ramps per 0x605B)
        State.QUICK_STOP_ACTIVE: _C.DISABLE_VOLTAGE,       # 12
        State.FAULT_REACTION_ACTIVE: _C.DISABLE_VOLTAGE,
        State.FAULT: _C.DISABLE_VOLTAGE,
    },
}
del _C

#: Same table as a tuple indexed by ``int(State)``, per goal (hot path).
CONTROLWORD_BY_STATE: Final[dict[Goal, tuple[int, ...]]] = {
    goal: tuple(int(table[s]) for s in State) for goal, table in CONTROLWORD_TOWARD.items()
}


def controlword_toward(goal: Goal, state: State) -> int:
    """The controlword that moves a drive in ``state`` one transition toward ``goal``."""
    return int(CONTROLWORD_TOWARD[goal][state])


@dataclass(frozen=True)
class Timeouts:
    """Named timeouts of the master's blocking steps [s]."""

    #: NMT reset -> boot-up message from every drive.
    bootup_s: float = 2.0
    #: One SDO request -> response.
    sdo_s: float = 0.5
    #: One state-machine transition (controlword sent -> statusword shows the new state).
    transition_s: float = 0.5
    #: Quick stop / shutdown -> every wheel stands (or the drive left OPERATION ENABLED).
    stop_s: float = 2.0


# ----------------------------------------------------------------------------- drive side


def decode_command(controlword: int, previous_controlword: int = 0) -> Command | None:
    """The device control command a controlword carries (CiA 402 table 28).

    ``FAULT_RESET`` only on the rising edge of bit 7 (``previous_controlword`` had it clear);
    a held bit 7 decodes as ``None`` (no command). Bits 4-6, 8 and up are mode specific and ignored.
    """
    if controlword & CW_FAULT_RESET_BIT:
        if previous_controlword & CW_FAULT_RESET_BIT:
            return None
        return Command.FAULT_RESET
    if controlword & 0x02 == 0:                  # xxxx xx0x
        return Command.DISABLE_VOLTAGE
    if controlword & 0x06 == 0x02:               # xxxx x01x
        return Command.QUICK_STOP
    if controlword & 0x07 == 0x06:               # xxxx x110
        return Command.SHUTDOWN
    if controlword & 0x0F == 0x07:               # xxxx 0111 (switch on / disable operation)
        return Command.SWITCH_ON
    if controlword & 0x0F == 0x0F:               # xxxx 1111
        return Command.ENABLE_OPERATION
    return None


_S = State
#: (state, command) -> next state: the command-driven transitions of the CiA 402 diagram.
#: Pairs not listed leave the state unchanged. QUICK STOP ACTIVE -> OPERATION ENABLED (16)
#: is only allowed for quick stop option codes 5-8; the drive checks that before using it.
TRANSITIONS: Final[dict[tuple[State, Command], State]] = {
    (_S.SWITCH_ON_DISABLED, Command.SHUTDOWN): _S.READY_TO_SWITCH_ON,            # 2
    (_S.READY_TO_SWITCH_ON, Command.SWITCH_ON): _S.SWITCHED_ON,                  # 3
    (_S.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION): _S.SWITCHED_ON,           # 3 (x111)
    (_S.SWITCHED_ON, Command.ENABLE_OPERATION): _S.OPERATION_ENABLED,            # 4
    (_S.OPERATION_ENABLED, Command.SWITCH_ON): _S.SWITCHED_ON,                   # 5
    (_S.SWITCHED_ON, Command.SHUTDOWN): _S.READY_TO_SWITCH_ON,                   # 6
    (_S.READY_TO_SWITCH_ON, Command.QUICK_STOP): _S.SWITCH_ON_DISABLED,          # 7
    (_S.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,     # 7
    (_S.OPERATION_ENABLED, Command.SHUTDOWN): _S.READY_TO_SWITCH_ON,             # 8
    (_S.OPERATION_ENABLED, Command.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,      # 9
    (_S.SWITCHED_ON, Command.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,            # 10
    (_S.SWITCHED_ON, Command.QUICK_STOP): _S.SWITCH_ON_DISABLED,                 # 10
    (_S.OPERATION_ENABLED, Command.QUICK_STOP): _S.QUICK_STOP_ACTIVE,            # 11
    (_S.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE): _S.SWITCH_ON_DISABLED,      # 12
    (_S.FAULT, Command.FAULT_RESET): _S.SWITCH_ON_DISABLED,                      # 15
    (_S.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION): _S.OPERATION_ENABLED,      # 16
}
del _S


def next_state(state: State, command: Command | None) -> State:
    """Drive side: the state after ``command`` in ``state`` (unchanged if no transition)."""
    if command is None:
        return state
    return TRANSITIONS.get((state, command), state)
