"""The threaded supervisor's timing rules: on-time splices adopted at their effect time, late ones and
silence are failures, late estimates are not."""

from __future__ import annotations

import threading

import numpy as np

from crhil.execution.supervisor import CycleSample, SupervisorOutput, ThreadedSupervisor

LATENCY_NS = 100
SPLICE = object()


class _Work:
    """Answers each sample when the test lets it, with a splice if asked."""

    latency_ns = LATENCY_NS

    def __init__(self, splice: bool) -> None:
        self.go = threading.Event()
        self.splice = splice

    def process(self, sample: CycleSample) -> SupervisorOutput:
        self.go.wait(10.0)
        return SupervisorOutput(sample_ns=sample.t_ns, effect_ns=sample.t_ns + LATENCY_NS,
                                splice=SPLICE if self.splice else None)  # type: ignore[arg-type]


def _sample(t_ns: int) -> CycleSample:
    return CycleSample(t_ns=t_ns, tensions_n=np.zeros(4), excursions_m=np.zeros(4), length_m=0.0,
                       tau_cmd=np.zeros(3))


def _answered(runner: ThreadedSupervisor) -> None:
    assert runner.wait_answered(10.0)


def test_a_splice_that_arrives_before_its_effect_time_is_adopted_then() -> None:
    work = _Work(splice=True)
    with ThreadedSupervisor(work, timeout_ns=1000) as runner:  # type: ignore[arg-type]
        runner.submit(_sample(0))
        assert runner.due(50) == ([], None)
        work.go.set()
        _answered(runner)
        assert runner.due(99) == ([], None)  # in hand, not yet in effect
        ready, failure = runner.due(100)
        assert failure is None and [o.splice for o in ready] == [SPLICE]
        assert runner.settled(0)


def test_a_splice_that_arrives_after_the_cycle_passed_its_effect_time_is_a_failure() -> None:
    work = _Work(splice=True)
    with ThreadedSupervisor(work, timeout_ns=1000) as runner:  # type: ignore[arg-type]
        runner.submit(_sample(0))
        assert runner.due(100) == ([], None)  # the cycle sends the old trajectory at the effect time
        work.go.set()
        _answered(runner)
        _, failure = runner.due(102)
        assert failure is not None and failure.reason == "supervisor_failed"
        assert "splice arrived" in failure.message


def test_a_late_estimate_is_only_late_and_silence_beyond_the_timeout_is_a_failure() -> None:
    work = _Work(splice=False)
    with ThreadedSupervisor(work, timeout_ns=1000) as runner:  # type: ignore[arg-type]
        runner.submit(_sample(0))
        assert runner.due(500) == ([], None)
        assert runner.due(1000) == ([], None)
        _, failure = runner.due(1001)
        assert failure is not None and "no estimate for" in failure.message
        work.go.set()
    work = _Work(splice=False)
    with ThreadedSupervisor(work, timeout_ns=1000) as runner:  # type: ignore[arg-type]
        runner.submit(_sample(0))
        assert runner.due(500) == ([], None)
        work.go.set()
        _answered(runner)
        ready, failure = runner.due(600)
        assert failure is None and len(ready) == 1
