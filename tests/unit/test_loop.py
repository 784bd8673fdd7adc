from crhil.clock import SimulatedClock
from crhil.execution.loop import FixedRateLoop


def test_loop_runs_at_its_rate_on_a_simulated_clock() -> None:
    clock = SimulatedClock()
    loop = FixedRateLoop(clock, 200.0)
    seen = []

    def step(tick):
        seen.append(tick.now_ns)
        return tick.cycle < 9

    stats = loop.run(step)
    assert stats.cycles == 10
    assert seen == [i * 5_000_000 for i in range(10)]
    assert stats.overruns == 0


def test_overruns_are_counted_and_missed_slots_skipped() -> None:
    clock = SimulatedClock()
    loop = FixedRateLoop(clock, 100.0)
    starts = []

    def step(tick):
        starts.append(tick.deadline_ns)
        if tick.cycle == 2:
            clock.advance(25_000_000)  # a 25 ms stall inside the step
        return tick.cycle < 5

    stats = loop.run(step)
    assert stats.overruns == 1
    assert stats.skipped_slots == 2
    # After the stall the loop resumes on the period grid, not in a burst.
    assert starts == [0, 10_000_000, 20_000_000, 50_000_000, 60_000_000, 70_000_000]


class _LateClock(SimulatedClock):
    """Wakes ``late_ns[k]`` after the k-th deadline it is asked to sleep to."""

    def __init__(self, late_ns: list[int]) -> None:
        super().__init__()
        self._late = iter(late_ns)

    def sleep_until(self, t_ns: int) -> None:
        super().sleep_until(t_ns + next(self._late, 0))


def test_period_jitter_and_worst_period_are_start_to_start() -> None:
    # 101 steps at 1 kHz; the 51st wakes 300 us late. Two periods stray by
    # 300 us (one long, the next short), 98 are exact: the p99 is 300 us.
    late = [0] * 101
    late[50] = 300_000
    loop = FixedRateLoop(_LateClock(late), 1000.0)
    stats = loop.run(lambda tick: tick.cycle < 100)
    assert stats.cycles == 101 and stats.overruns == 0
    assert stats.worst_period_us == 1300.0
    assert stats.period_jitter_us_p99 == 300.0
    assert stats.as_dict()["control_rate_hz"] == 1000.0


def test_an_overrun_shows_in_the_worst_period_and_the_gap_between_runs_does_not() -> None:
    clock = SimulatedClock()
    loop = FixedRateLoop(clock, 100.0)

    def stalls(tick):
        if tick.cycle == 2:
            clock.advance(25_000_000)
        return tick.cycle < 5

    loop.run(stalls)
    clock.advance(1_000_000_000)  # between two phases
    stats = loop.run(lambda tick: tick.cycle < 5)
    # Starts 0, 10, 20, 50, 60, 70 ms: the stall's slot is a 30 ms period.
    assert stats.worst_period_us == 30_000.0
    assert stats.cycles == 12
    exact = FixedRateLoop(SimulatedClock(), 100.0).run(lambda tick: tick.cycle < 5)
    assert exact.worst_period_us == 10_000.0 and exact.period_jitter_us_p99 == 0.0


def test_after_runs_outside_the_measured_compute_but_inside_the_deadline() -> None:
    import time

    clock = SimulatedClock()
    loop = FixedRateLoop(clock, 100.0, cpu_time=True)
    seen = []

    def after(tick):
        seen.append(tick.cycle)
        spin_until = time.perf_counter_ns() + 3_000_000  # 3 ms of work that is not the cycle's
        while time.perf_counter_ns() < spin_until:
            pass
        if tick.cycle == 1:
            clock.advance(15_000_000)  # and one that makes the next deadline late

    stats = loop.run(lambda tick: tick.cycle < 3, after=after)
    assert seen == [0, 1, 2, 3]
    assert stats.overruns == 1
    # Neither the wall nor the CPU figure of the steps counts the 3 ms.
    assert stats.compute_us_max < 3000.0
    assert stats.compute_cpu_us_p99 < 3000.0


def test_cpu_time_counts_the_steps_own_work() -> None:
    import time

    def busy(tick):
        spin_until = time.perf_counter_ns() + 2_000_000
        while time.perf_counter_ns() < spin_until:
            pass
        return tick.cycle < 4

    stats = FixedRateLoop(SimulatedClock(), 100.0, cpu_time=True).run(busy)
    # A spinning step is all CPU (a preempted one would count less CPU than wall; never more).
    assert 0.0 < stats.compute_cpu_us_p50 <= stats.compute_us_p50 + 50.0
    assert stats.as_dict()["cycle_cpu_us_p99"] == stats.compute_cpu_us_p99
    assert FixedRateLoop(SimulatedClock(), 100.0).run(busy).compute_cpu_us_p99 is None  # not asked for
