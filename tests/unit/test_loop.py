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
