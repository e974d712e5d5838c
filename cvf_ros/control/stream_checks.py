"""
Checks of a recorded pose stream against its own statistics, before it counts as a motion.

A recording is one demonstration only if its poses come from one publisher sampling one
motion. Each check below looks for what a second publisher, a stalled publisher or a tracking
glitch leave in the stamps and positions, measured against the stream itself (its median
sampling period, its typical step), so a slow 20 Hz teleoperation and a 1 kHz arm stream are
judged alike:

- **gap**: two stamps further apart than the bag reader's split gap, ``max(0.5 s, 20 median
  periods)`` (the same stream recorded in a bag would be cut there);
- **burst**: ``BURST_RUN`` or more consecutive steps shorter than ``BURST_FRACTION`` of the
  median period (poses queued during a stall and stamped when sent, not when sampled: their
  timing is wrong);
- **jump**: one step longer than ``JUMP_FACTOR`` times the stream's 90th-percentile step and
  than ``JUMP_EXTENT_FRACTION`` of the recording's extent (a teleport);
- **alternation**: in more than ``ALTERNATION_FRACTION`` of the steps the pose comes back to
  where it was two poses before (two interleaved streams, e.g. a simulator still publishing).

Positions are (T, 3) in the pose's length unit (m), times (T,) in seconds.
"""

from typing import Optional

from cvf_ros.data.bags import GAP_PERIODS, MIN_DEFAULT_GAP
import numpy as np

MIN_SAMPLES_FOR_STATISTICS = 10
BURST_FRACTION = 0.1
BURST_RUN = 5
JUMP_FACTOR = 20.0
JUMP_EXTENT_FRACTION = 0.05
ALTERNATION_STEP_FRACTION = 0.02    # steps shorter than this fraction of the extent are noise
ALTERNATION_FRACTION = 0.2


def _ms(seconds: float) -> str:
    return f'{seconds * 1e3:.3g} ms'


def stream_rejection(times, positions) -> Optional[str]:
    """
    Return why (T,) times s and (T, 3) positions are not one sampled motion, or None.

    Recordings of fewer than ``MIN_SAMPLES_FOR_STATISTICS`` poses have no statistics to judge
    them by and pass (the demonstration's own validation still applies).
    """
    times = np.asarray(times, dtype=float).reshape(-1)
    positions = np.asarray(positions, dtype=float).reshape(times.shape[0], -1)
    if times.shape[0] < MIN_SAMPLES_FOR_STATISTICS:
        return None
    dt = np.diff(times)
    period = float(np.median(dt))
    if not period > 0.0:
        return None   # repeated stamps: the demonstration's validation names them
    gap = max(MIN_DEFAULT_GAP, GAP_PERIODS * period)
    worst = int(np.argmax(dt))
    if dt[worst] > gap:
        return (f'a {dt[worst]:.3g} s gap in the pose stamps at {times[worst] - times[0]:.3g} s '
                f'(median period {_ms(period)}; gaps over max({MIN_DEFAULT_GAP:g} s, '
                f'{GAP_PERIODS:g} periods) = {gap:.3g} s split a bag stream): the publisher '
                'stalled, record it again')
    short = dt < BURST_FRACTION * period
    run, longest, end = 0, 0, 0
    for k, flag in enumerate(short):
        run = run + 1 if flag else 0
        if run > longest:
            longest, end = run, k
    if longest >= BURST_RUN:
        start = end - longest + 1
        spacing = float(np.mean(dt[start:end + 1]))
        return (f'a burst of {longest + 1} poses {_ms(spacing)} apart at '
                f'{times[start] - times[0]:.3g} s (median period {_ms(period)}): poses '
                'stamped when sent, not when sampled (a stalled publisher?), record it again')
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    extent = float(np.linalg.norm(positions.max(axis=0) - positions.min(axis=0)))
    typical = float(np.quantile(steps, 0.9))
    worst = int(np.argmax(steps))
    if steps[worst] > JUMP_FACTOR * typical and steps[worst] > JUMP_EXTENT_FRACTION * extent:
        return (f'the pose jumps {steps[worst]:.3g} in one step at '
                f'{times[worst + 1] - times[0]:.3g} s ({steps[worst] / max(typical, 1e-300):.3g}'
                f" times the stream's 90th-percentile step {typical:.3g}): a tracking glitch "
                'or another publisher, record it again')
    back = np.linalg.norm(positions[2:] - positions[:-2], axis=1)
    pairs = np.minimum(steps[1:], steps[:-1])
    alternating = (back < 0.5 * pairs) & (pairs > ALTERNATION_STEP_FRACTION * extent)
    fraction = float(np.mean(alternating))
    if fraction > ALTERNATION_FRACTION:
        return (f'in {100 * fraction:.0f} % of the steps the pose returns to where it was two '
                'poses before: two interleaved pose streams (another publisher on pose?), '
                'record it again with one')
    return None
