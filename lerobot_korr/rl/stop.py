"""Ctrl-C and SIGTERM for a training run: the first one asks the loop to stop at the next rollout step
and save; the run then resumes from that checkpoint."""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
import time
from collections.abc import Iterator
from typing import Any

logger = logging.getLogger(__name__)


class StopFlag:
    """Set by the first SIGINT/SIGTERM: the loop saves a checkpoint and exits. A second one aborts at once,
    unless it comes within a second of the first: under torchrun, a Ctrl-C reaches each trainer process
    from the terminal and again from the launcher, which forwards it."""

    REPEAT_WINDOW_S = 1.0

    def __init__(self) -> None:
        self.requested = False
        self._requested_at = 0.0
        self._previous: dict[int, Any] = {}

    def __call__(self) -> bool:
        return self.requested

    def _handle(self, signum: int, frame: Any) -> None:
        if self.requested:
            if time.monotonic() - self._requested_at < self.REPEAT_WINDOW_S:
                return
            raise KeyboardInterrupt
        self.requested, self._requested_at = True, time.monotonic()
        logger.warning("Stop requested (%s): saving a checkpoint and exiting.", signal.Signals(signum).name)

    @contextlib.contextmanager
    def installed(self) -> Iterator[StopFlag]:
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        try:
            yield self
        finally:
            for sig, handler in self._previous.items():
                signal.signal(sig, handler)
