"""`TrainClock`: training seconds count every step's wall time, a slow step in full, a stopped process not."""
import pytest

from ppsmm.train_clock import MIN_STEPS, PAUSE_FACTOR, TrainClock


class FakeTime:
    def __init__(self):
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def run(clock: TrainClock, now: FakeTime, steps: list[float]) -> None:
    for dt in steps:
        now.t += dt
        clock.tick()


def test_steps_are_counted_a_stop_is_left_out_and_kept_apart():
    now = FakeTime()
    clock = TrainClock(now=now)
    run(clock, now, [0.5] * 10)
    assert clock.seconds == pytest.approx(5.0) and clock.paused == 0
    run(clock, now, [900.0])  # a kill -STOP while the test suite ran: counted at the median step
    assert clock.seconds == pytest.approx(5.5) and clock.paused == pytest.approx(899.5)
    run(clock, now, [1.5] * 10)  # sharing the cores: 3x slower steps are training time
    assert clock.seconds == pytest.approx(20.5) and clock.paused == pytest.approx(899.5)


def test_the_first_steps_are_never_called_a_pause_and_a_resumed_clock_adds_on():
    now = FakeTime()
    clock = TrainClock(seconds=100.0, paused=7.0, now=now)
    run(clock, now, [30.0] + [0.5] * (MIN_STEPS - 1))  # a slow first step (caches built): no median yet
    assert clock.seconds == pytest.approx(100.0 + 30.0 + 0.5 * (MIN_STEPS - 1)) and clock.paused == 7.0
    run(clock, now, [0.5 * PAUSE_FACTOR * 0.99])  # just under the threshold: a slow step, counted
    assert clock.paused == 7.0
