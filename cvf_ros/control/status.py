"""
What the nodes report on ``/diagnostics``, without ROS: event rates and one status per node.

A :class:`Status` is what a ``diagnostic_msgs/DiagnosticStatus`` carries (level, name,
message, key-value pairs); the nodes convert it. Levels follow diagnostic_msgs: ``OK`` 0,
``WARN`` 1, ``ERROR`` 2.
"""

from dataclasses import dataclass, field
import math
import threading
from typing import List, Optional, Tuple

OK, WARN, ERROR = 0, 1, 2


@dataclass
class Status:
    """
    One diagnostic status.

    :param name: e.g. ``'cvf_policy: command loop'``.
    :param level: OK, WARN or ERROR (the worst problem noted).
    :param message: one line: the problems, or the state when there are none.
    :param values: (key, value) pairs, values as strings with their unit.
    """

    name: str
    level: int = OK
    message: str = ''
    values: List[Tuple[str, str]] = field(default_factory=list)
    _problems: List[str] = field(default_factory=list)

    def add(self, key: str, value) -> None:
        """Add a key-value pair (the value as text)."""
        self.values.append((key, str(value)))

    def problem(self, level: int, text: str) -> None:
        """Note a problem: the level rises to at least ``level``, ``text`` joins the message."""
        self.level = max(self.level, level)
        self._problems.append(text)

    def finish(self, state: str) -> 'Status':
        """Set the message from the problems, or ``state`` when there are none; return self."""
        self.message = '; '.join(self._problems) if self._problems else state
        return self


class RateMeter:
    """
    Counts events (any thread) and reports their rate over the time since the last report.

    :meth:`tick` is one integer addition (the command loop calls it every period).
    """

    def __init__(self):
        self.count = 0
        self.last: Optional[float] = None      # when the last event happened (caller's clock)
        self._reported = (0, None)
        self._lock = threading.Lock()

    def tick(self, now: float) -> None:
        """Count one event at ``now`` s."""
        self.count += 1
        self.last = now

    def rate(self, now: float) -> float:
        """Return events per second since the previous call (nan on the first call)."""
        with self._lock:
            count, then = self._reported
            self._reported = (self.count, now)
        if then is None or now <= then:
            return math.nan
        return (self.count - count) / (now - then)

    def age(self, now: float) -> float:
        """Return seconds since the last event (inf if none)."""
        return math.inf if self.last is None else now - self.last


def seconds(value: float) -> str:
    """Format a duration (s) for a diagnostic value ('never' for inf)."""
    return 'never' if math.isinf(value) else f'{value:.3g} s'


def hertz(value: float) -> str:
    """Format a rate (Hz) for a diagnostic value."""
    return 'n/a' if math.isnan(value) else f'{value:.4g} Hz'
