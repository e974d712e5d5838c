"""
Pacing a background thread's work around the command ticks (no ROS).

A Python process has one interpreter lock: a background thread that holds it when the command
thread wakes makes the tick wait for its switch intervals, and longer when the operating
system has descheduled that thread meanwhile (a fit beside the policy). Work paced by
:class:`TickSlices` runs in short slices, each right after a tick, while the command thread
sleeps until its next deadline.
"""

import threading
import time

# A slice's length, s: well inside the gap between ticks at 500 Hz (most of 2 ms).
SLICE_S = 5e-4


class TickSlices:
    """
    Pace a background thread's work into slices between command ticks.

    The command thread calls :meth:`tick_done` after each tick; the background thread calls
    the object between small steps of its work: once a slice has lasted ``slice_s`` it waits
    (without the interpreter lock) until the next tick is done, or ``timeout`` s.
    """

    def __init__(self, slice_s: float = SLICE_S, timeout: float = 0.05, clock=time.monotonic):
        self._done = threading.Event()
        self._slice, self._timeout = float(slice_s), float(timeout)
        self._clock = clock
        self._since = clock()

    def tick_done(self) -> None:
        """Say that a tick has ended (the command thread, after each tick)."""
        self._done.set()

    def start(self) -> None:
        """Begin a slice now (at the start of a piece of work)."""
        self._since = self._clock()

    def __call__(self) -> None:
        """Return at once within the slice; else wait for the next tick's end, then go on."""
        if self._clock() - self._since < self._slice:
            return
        self._done.clear()
        self._done.wait(self._timeout)
        self._since = self._clock()
