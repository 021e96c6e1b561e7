"""Bus traces through python-can's loggers: candump ``.log``, Vector ``.asc``, ``.blf``
(and whatever else ``can.Logger`` picks by suffix: ``.csv``, ``.trc``, ``.txt``).

The master records what it receives (as a Notifier listener) and what it sends (from the
loop's thread), so the trace holds both directions in the order they happened. Each bus has
one name in the file, whichever direction a frame went: received frames carry the name the
interface gave the bus (a private ``drma-vcan-<pid>-…`` id on the virtual bus), sent ones the
description's channel, and both are written under the bus's one trace name, so ``canplayer``
replays one bus onto one interface.
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from pathlib import Path

import can

from ..errors import BackendError

SUFFIXES = (".log", ".asc", ".blf", ".csv", ".trc", ".txt")


def check_trace_path(path: str | Path) -> Path:
    """``path`` as a trace file python-can can write, or a BackendError saying why not."""
    path = Path(path)
    if path.suffix.lower() not in SUFFIXES:
        raise BackendError(f"trace file {path} must end in one of {', '.join(SUFFIXES)} (candump .log, .asc, .blf, ...)")
    if not path.parent.exists():
        raise BackendError(f"cannot write trace {path}: directory {path.parent} does not exist")
    return path


def bus_channel_id(bus: can.BusABC) -> str | None:
    """The channel name an interface writes into the frames it receives (``msg.channel``):
    the virtual bus's channel id, a SocketCAN interface name, ..."""
    ident = getattr(bus, "channel_id", None)
    if ident is None and isinstance(getattr(bus, "channel", None), str):
        ident = bus.channel
    return None if ident is None else str(ident)


class BusTrace(can.Listener):
    """One trace file for one or more channels; thread-safe. ``names``: every name a bus is
    known by (its description channel, the interface's channel id) → the one name the file
    gives that bus."""

    def __init__(self, path: str | Path, names: Mapping[str, str] | None = None) -> None:
        self.path = check_trace_path(path)
        self.names = dict(names or {})
        self._lock = threading.Lock()
        self._writer = can.Logger(str(self.path))
        self.frames = 0
        self._closed = False

    def on_message_received(self, msg: can.Message) -> None:
        if msg.channel is not None:
            msg.channel = self.names.get(str(msg.channel), msg.channel)
        with self._lock:
            if not self._closed:
                self._writer.on_message_received(msg)
                self.frames += 1

    def sent(self, msg: can.Message, channel: str) -> None:
        """Record a frame the master sent (python-can does not echo them back)."""
        if msg.timestamp == 0.0:
            import time

            msg.timestamp = time.time()
        msg.channel = channel
        msg.is_rx = False
        self.on_message_received(msg)

    def stop(self) -> None:
        with self._lock:
            if not self._closed:
                self._closed = True
                self._writer.stop()


def read_trace(path: str | Path) -> list[can.Message]:
    """All frames of a trace file (python-can's readers, by suffix)."""
    return list(can.LogReader(str(path)))
