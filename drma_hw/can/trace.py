"""Bus traces through python-can's loggers: candump ``.log``, Vector ``.asc``, ``.blf``
(and whatever else ``can.Logger`` picks by suffix: ``.csv``, ``.trc``, ``.txt``).

The master records what it receives (as a Notifier listener) and what it sends (from the
loop's thread), so the trace holds both directions in the order they happened.
"""

from __future__ import annotations

import threading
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


class BusTrace(can.Listener):
    """One trace file for one or more channels; thread-safe."""

    def __init__(self, path: str | Path) -> None:
        self.path = check_trace_path(path)
        self._lock = threading.Lock()
        self._writer = can.Logger(str(self.path))
        self.frames = 0
        self._closed = False

    def on_message_received(self, msg: can.Message) -> None:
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
