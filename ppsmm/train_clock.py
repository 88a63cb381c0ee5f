"""Training wall time that a stopped process does not inflate.

A training loop's recorded seconds are its cost (the bench's *train (s)* column). Measured as `time.time() - start`,
they also count every stretch the process did not run at all: a `kill -STOP` (the bench's workers were paused that
way while the test suite ran beside them: 600-900 s a time), a laptop asleep. `TrainClock` is ticked once per step
and counts each step's wall time, except that a step longer than `PAUSE_FACTOR` times the median of the steps
before it is counted at that median and the rest is kept apart as `paused` seconds. A slower step from sharing the
cores (2-3x, measured with two bench processes and a test run on 2 cores) is counted in full.
"""
from __future__ import annotations

import statistics
import time
from collections import deque
from typing import Callable

# A step this many times the recent median is a stop, not a slow step: sharing 2 cores slows a step 2-3x, and a
# checkpoint write adds about a step; a stopped process's step is hundreds of times the median.
PAUSE_FACTOR = 20.0
WINDOW = 50  # steps in the running median
MIN_STEPS = 5  # steps timed before any step can be called a pause


class TrainClock:
    """`TrainClock(seconds, paused)` resumes a loop's counted seconds and paused seconds; `tick()` once per step.

    Attributes: seconds (counted training time), paused (time left out as stops).
    """

    def __init__(self, seconds: float = 0.0, paused: float = 0.0, now: Callable[[], float] = time.time):
        self.seconds, self.paused, self._now = float(seconds), float(paused), now
        self._last, self._recent = now(), deque(maxlen=WINDOW)

    def tick(self) -> float:
        """Count the time since the last tick (or since the clock was made); returns the counted seconds."""
        now = self._now()
        step, self._last = now - self._last, now
        if len(self._recent) >= MIN_STEPS:
            typical = statistics.median(self._recent)
            if step > PAUSE_FACTOR * typical:
                self.paused += step - typical
                step = typical
        self._recent.append(step)
        self.seconds += step
        return self.seconds
