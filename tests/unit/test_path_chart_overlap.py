"""The charts of consecutive waypoints cover the step between them, so the motion stays in the plan's charts.

Two charts that each hold one end of an edge can leave a gap between them
(the two-tree planner's join is where it showed): the chart monitor then
sees an estimate that follows the plan in none of its charts, and replans
for nothing.
"""

from __future__ import annotations

import numpy as np
import pytest

from crhil.execution.plan_view import ExecutionPlan
from crhil.planning.atlas import membership
from tests.conftest import PLANS, write_plan_file


def _unshared_pairs(plan) -> list[int]:  # type: ignore[no-untyped-def]
    x = np.hstack([plan.lams, plan.taus])
    bad = []
    for i in range(len(x) - 1):
        a, b = plan.charts[int(plan.chart_ids[i])], plan.charts[int(plan.chart_ids[i + 1])]
        for t in (0.25, 0.5, 0.75):  # points of the step (on the chord; the manifold bends little over it)
            y = (1.0 - t) * x[i] + t * x[i + 1]
            if not (membership(a, y, plan.metric).valid or membership(b, y, plan.metric).valid):
                bad.append(i)
                break
    return bad


@pytest.mark.parametrize("name", ["bar", "scenario1", "scenario2"])
def test_the_charts_of_each_consecutive_pair_of_a_shipped_plan_cover_its_step(name) -> None:
    assert _unshared_pairs(ExecutionPlan.from_plan_file(PLANS / f"{name}.mcap")) == []


# The one-tree AtlasRRT* over the robot's whole tension range plans bar in none of seeds 0-4 at 300
# nodes (plans/README.md): its path here is scenario 2's.
@pytest.mark.parametrize("problem,planner", [("bar", "atlas-birrt-star"), ("scenario2", "atlas-rrt-star"),
                                              ("scenario2", "rrt-star-tau")])
def test_every_planner_writes_paths_whose_charts_cover_every_step(request, tmp_path, problem,
                                                                           planner) -> None:
    path = write_plan_file(request.getfixturevalue(problem), tmp_path / "plan.mcap", planner=planner)
    assert _unshared_pairs(ExecutionPlan.from_plan_file(path)) == []
