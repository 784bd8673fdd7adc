from crhil.clock import SimulatedClock, WallClock


def test_simulated_clock_runs_callbacks_in_time_order() -> None:
    clock = SimulatedClock()
    seen: list[tuple[str, int]] = []
    clock.every(1_000, lambda t: seen.append(("a", t)))
    h = clock.every(1_500, lambda t: seen.append(("b", t)))
    clock.sleep_until(3_000)
    assert seen == [("a", 1000), ("b", 1500), ("a", 2000), ("a", 3000), ("b", 3000)]
    assert clock.now_ns() == 3_000
    clock.cancel(h)
    clock.advance(1_600)
    assert seen[-1] == ("a", 4000)
    assert clock.now_ns() == 4_600


def test_wall_clock_sleeps_until_the_deadline() -> None:
    clock = WallClock()
    t0 = clock.now_ns()
    clock.sleep_until(t0 + 2_000_000)
    assert clock.now_ns() >= t0 + 2_000_000


def test_a_clock_says_whether_its_time_is_simulated() -> None:
    assert SimulatedClock().simulated is True
    assert WallClock().simulated is False
