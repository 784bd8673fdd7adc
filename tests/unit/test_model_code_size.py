"""The generated model code holds one step and one field term, whatever the obstacle count."""

from __future__ import annotations

import os
import tempfile

import casadi as ca
import pytest

from crhil.model import energy, rod
from crhil.model.rod import Layout


def _generated_bytes(layout: Layout) -> int:
    functions = [*rod.build_functions(layout), energy.build_stability(layout)]
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator("model.c", {"with_header": False})
        for f in functions:
            gen.add(f)
        gen.generate(tmp + os.sep)
        return os.path.getsize(os.path.join(tmp, "model.c"))


@pytest.mark.parametrize("n_steps", [24, 40])
def test_sixteen_obstacles_generate_about_the_code_of_one(n_steps) -> None:  # type: ignore[no-untyped-def]
    one = _generated_bytes(Layout(n_steps, 1))
    two = _generated_bytes(Layout(n_steps, 2))
    sixteen = _generated_bytes(Layout(n_steps, 16))
    # Before the kernels were mapped over the obstacles, the code doubled
    # with each obstacle (1.8 MB for one, 22 MB for four). What is left
    # growing is constant data (the crossing order's n x n masks).
    assert sixteen < 1.35 * one, (one, sixteen)
    assert sixteen - two < 0.25 * one, (one, two, sixteen)
