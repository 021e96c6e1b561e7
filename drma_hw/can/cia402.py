"""The CiA 402 drive state machine as tables (after canopen's ``profiles/p402.py``, with
IntEnums and the standard's transition numbers).

Both sides use these: the emulator to decide what a controlword does, the master to find
the controlword for the next step towards a wanted state and to decode statuswords.
"""

from __future__ import annotations

import enum


class State(enum.IntEnum):
    NOT_READY_TO_SWITCH_ON = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


# Statusword (mask, value) per state — CiA 402 table 30.
STATUSWORD: dict[State, tuple[int, int]] = {
    State.NOT_READY_TO_SWITCH_ON: (0x4F, 0x00),
    State.SWITCH_ON_DISABLED: (0x4F, 0x40),
    State.READY_TO_SWITCH_ON: (0x6F, 0x21),
    State.SWITCHED_ON: (0x6F, 0x23),
    State.OPERATION_ENABLED: (0x6F, 0x27),
    State.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    State.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    State.FAULT: (0x4F, 0x08),
}

# Statusword bits beyond the state.
SW_VOLTAGE_ENABLED = 1 << 4
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_FOLLOWING_TARGET = 1 << 12  # CSP: the drive follows the target value
SW_FOLLOWING_ERROR = 1 << 13  # CSP: following error


class Command(enum.IntEnum):
    """Device-control commands and the controlword a master sends for each."""

    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    DISABLE_OPERATION = 0x0007  # same bits as SWITCH_ON, different source state
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080


# Controlword (mask, value) of each command — CiA 402 table 28. Order matters: the first
# match wins (quick stop and disable voltage before the others).
_COMMAND_BITS: tuple[tuple[str, int, int], ...] = (
    ("DISABLE_VOLTAGE", 0x0082, 0x0000),
    ("QUICK_STOP", 0x0086, 0x0002),
    ("SHUTDOWN", 0x0087, 0x0006),
    ("SWITCH_ON", 0x008F, 0x0007),
    ("ENABLE_OPERATION", 0x008F, 0x000F),
)

# (state, command) → (next state, transition number). Fault reset (15) is an edge on bit 7,
# handled by :func:`next_state`.
TRANSITIONS: dict[tuple[State, str], tuple[State, int]] = {
    (State.SWITCH_ON_DISABLED, "SHUTDOWN"): (State.READY_TO_SWITCH_ON, 2),
    (State.READY_TO_SWITCH_ON, "SWITCH_ON"): (State.SWITCHED_ON, 3),
    (State.READY_TO_SWITCH_ON, "ENABLE_OPERATION"): (State.OPERATION_ENABLED, 3),  # 3 + 4 in one go
    (State.SWITCHED_ON, "ENABLE_OPERATION"): (State.OPERATION_ENABLED, 4),
    (State.OPERATION_ENABLED, "SWITCH_ON"): (State.SWITCHED_ON, 5),  # disable operation
    (State.SWITCHED_ON, "SHUTDOWN"): (State.READY_TO_SWITCH_ON, 6),
    (State.READY_TO_SWITCH_ON, "DISABLE_VOLTAGE"): (State.SWITCH_ON_DISABLED, 7),
    (State.READY_TO_SWITCH_ON, "QUICK_STOP"): (State.SWITCH_ON_DISABLED, 7),
    (State.OPERATION_ENABLED, "SHUTDOWN"): (State.READY_TO_SWITCH_ON, 8),
    (State.OPERATION_ENABLED, "DISABLE_VOLTAGE"): (State.SWITCH_ON_DISABLED, 9),
    (State.SWITCHED_ON, "DISABLE_VOLTAGE"): (State.SWITCH_ON_DISABLED, 10),
    (State.SWITCHED_ON, "QUICK_STOP"): (State.SWITCH_ON_DISABLED, 10),
    (State.OPERATION_ENABLED, "QUICK_STOP"): (State.QUICK_STOP_ACTIVE, 11),
    (State.QUICK_STOP_ACTIVE, "DISABLE_VOLTAGE"): (State.SWITCH_ON_DISABLED, 12),
    (State.QUICK_STOP_ACTIVE, "ENABLE_OPERATION"): (State.OPERATION_ENABLED, 16),
}

# What the master sends to go one step from a state towards OPERATION_ENABLED or down to
# SWITCH_ON_DISABLED: (from, to) → controlword (canopen's TRANSITIONTABLE, with numbers).
PATH: dict[tuple[State, State], tuple[int, int]] = {
    (State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON): (Command.SHUTDOWN, 2),
    (State.READY_TO_SWITCH_ON, State.SWITCHED_ON): (Command.SWITCH_ON, 3),
    (State.SWITCHED_ON, State.OPERATION_ENABLED): (Command.ENABLE_OPERATION, 4),
    (State.OPERATION_ENABLED, State.SWITCHED_ON): (Command.DISABLE_OPERATION, 5),
    (State.SWITCHED_ON, State.READY_TO_SWITCH_ON): (Command.SHUTDOWN, 6),
    (State.READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED): (Command.DISABLE_VOLTAGE, 7),
    (State.OPERATION_ENABLED, State.READY_TO_SWITCH_ON): (Command.SHUTDOWN, 8),
    (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE): (Command.QUICK_STOP, 11),
    (State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED): (Command.DISABLE_VOLTAGE, 12),
    (State.FAULT, State.SWITCH_ON_DISABLED): (Command.FAULT_RESET, 15),
}

_UP = (State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED)


def decode_statusword(sw: int) -> State:
    """The state a statusword reports."""
    for state, (mask, value) in STATUSWORD.items():
        if sw & mask == value:
            return state
    return State.NOT_READY_TO_SWITCH_ON


def statusword_of(state: State) -> int:
    """The state bits of a statusword (the value half of the table, with voltage enabled
    where the power stage is on)."""
    sw = STATUSWORD[state][1]
    if state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE,
                 State.FAULT_REACTION_ACTIVE, State.FAULT):
        sw |= SW_VOLTAGE_ENABLED
    return sw


def command_of(controlword: int) -> str | None:
    """Name of the device-control command in ``controlword`` (None: no valid command)."""
    for name, mask, value in _COMMAND_BITS:
        if controlword & mask == value:
            return name
    return None


def next_state(state: State, controlword: int, previous_controlword: int = 0) -> tuple[State, int | None]:
    """(state after the drive processes ``controlword``, transition number or None)."""
    if state == State.FAULT:
        if controlword & 0x80 and not previous_controlword & 0x80:
            return State.SWITCH_ON_DISABLED, 15
        return state, None
    if state in (State.FAULT_REACTION_ACTIVE, State.NOT_READY_TO_SWITCH_ON):
        return state, None
    cmd = command_of(controlword)
    if cmd is None:
        return state, None
    return TRANSITIONS.get((state, cmd), (state, None))


def step_towards(state: State, target: State) -> tuple[int, int] | None:
    """(controlword, transition number) for the next step from ``state`` to ``target``
    (OPERATION_ENABLED or SWITCH_ON_DISABLED); None when already there or no way."""
    if state == target:
        return None
    if state == State.FAULT:
        return PATH[(State.FAULT, State.SWITCH_ON_DISABLED)]
    if target == State.OPERATION_ENABLED:
        if state == State.QUICK_STOP_ACTIVE:
            return PATH[(State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED)]
        if state in _UP:
            nxt = _UP[_UP.index(state) + 1]
            return PATH[(state, nxt)]
        return None
    if target == State.SWITCH_ON_DISABLED:
        if state == State.OPERATION_ENABLED:
            return PATH[(State.OPERATION_ENABLED, State.READY_TO_SWITCH_ON)]
        if state == State.SWITCHED_ON:
            return PATH[(State.SWITCHED_ON, State.READY_TO_SWITCH_ON)]
        if state == State.READY_TO_SWITCH_ON:
            return PATH[(State.READY_TO_SWITCH_ON, State.SWITCH_ON_DISABLED)]
        if state == State.QUICK_STOP_ACTIVE:
            return PATH[(State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED)]
    return None
