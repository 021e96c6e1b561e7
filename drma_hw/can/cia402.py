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
    """Device-control commands (CiA 402 table 28); the value is the controlword a master
    sends for each."""

    DISABLE_VOLTAGE = 0x0000
    QUICK_STOP = 0x0002
    SHUTDOWN = 0x0006
    SWITCH_ON = 0x0007
    DISABLE_OPERATION = 0x0007  # same bits as SWITCH_ON (an alias), taken from Operation Enabled
    ENABLE_OPERATION = 0x000F
    FAULT_RESET = 0x0080  # acts on the rising edge of bit 7


# Controlword mask of each command — CiA 402 table 28 (the value is the command itself).
# Order matters: the first match wins (disable voltage and quick stop before the others).
# Fault reset is not decoded here: it is an edge, handled by :func:`next_state`.
COMMAND_MASK: dict[Command, int] = {
    Command.DISABLE_VOLTAGE: 0x0082,
    Command.QUICK_STOP: 0x0086,
    Command.SHUTDOWN: 0x0087,
    Command.SWITCH_ON: 0x008F,
    Command.ENABLE_OPERATION: 0x008F,
}

# What a drive does: (state, command) → (next state, transition number). Fault reset (15)
# is an edge on bit 7, handled by :func:`next_state`.
TRANSITIONS: dict[tuple[State, Command], tuple[State, int]] = {
    (State.SWITCH_ON_DISABLED, Command.SHUTDOWN): (State.READY_TO_SWITCH_ON, 2),
    (State.READY_TO_SWITCH_ON, Command.SWITCH_ON): (State.SWITCHED_ON, 3),
    (State.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION): (State.OPERATION_ENABLED, 3),  # 3 + 4 in one go
    (State.SWITCHED_ON, Command.ENABLE_OPERATION): (State.OPERATION_ENABLED, 4),
    (State.OPERATION_ENABLED, Command.DISABLE_OPERATION): (State.SWITCHED_ON, 5),
    (State.SWITCHED_ON, Command.SHUTDOWN): (State.READY_TO_SWITCH_ON, 6),
    (State.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, 7),
    (State.READY_TO_SWITCH_ON, Command.QUICK_STOP): (State.SWITCH_ON_DISABLED, 7),
    (State.OPERATION_ENABLED, Command.SHUTDOWN): (State.READY_TO_SWITCH_ON, 8),
    (State.OPERATION_ENABLED, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, 9),
    (State.SWITCHED_ON, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, 10),
    (State.SWITCHED_ON, Command.QUICK_STOP): (State.SWITCH_ON_DISABLED, 10),
    (State.OPERATION_ENABLED, Command.QUICK_STOP): (State.QUICK_STOP_ACTIVE, 11),
    (State.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE): (State.SWITCH_ON_DISABLED, 12),
    (State.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION): (State.OPERATION_ENABLED, 16),
}

# The steps the master takes: (from, to) → (command, transition number) — canopen's
# TRANSITIONTABLE with the standard's numbers. The single source of the master's routes
# (:data:`NEXT_STEP` is derived from it). Deliberately absent: 16 (quick stop → Operation
# Enabled would resume the old target without seeding it from the measured position) and
# 9/10 (the master powers down through Ready to Switch On).
PATH: dict[tuple[State, State], tuple[Command, int]] = {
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

# The states the master walks drives to.
TARGETS = (State.OPERATION_ENABLED, State.SWITCHED_ON, State.SWITCH_ON_DISABLED)


def _next_steps(path: dict[tuple[State, State], tuple[Command, int]]) -> dict[tuple[State, State], State]:
    """(state, target) → the next state on a shortest route through ``path``'s edges (ties:
    the edge listed first in ``path``, e.g. 8 before 11 on the way down)."""
    table: dict[tuple[State, State], State] = {}
    for target in TARGETS:
        # breadth first, backwards from the target: each state's first hop towards it
        frontier = [target]
        while frontier:
            reached = []
            for to in frontier:
                for frm, nxt in path:
                    if nxt == to and frm != target and (frm, target) not in table:
                        table[(frm, target)] = to
                        reached.append(frm)
            frontier = reached
    return table


# (state, target) → next state; no entry: already there or no route (e.g. from
# NOT_READY_TO_SWITCH_ON, which the drive leaves on its own).
NEXT_STEP: dict[tuple[State, State], State] = _next_steps(PATH)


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
    if state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON, State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE, State.FAULT):
        sw |= SW_VOLTAGE_ENABLED
    return sw


def command_of(controlword: int) -> Command | None:
    """The device-control command in ``controlword`` (None: no valid command)."""
    for cmd, mask in COMMAND_MASK.items():
        if controlword & mask == cmd:
            return cmd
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
