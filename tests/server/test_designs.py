"""The design worker (server/designs.py): the same schedule as built in-process, refusals as ValueError."""

from __future__ import annotations

import numpy as np
import pytest

from server.designs import Designer
from umm_engine.control.presets import get_preset
from umm_engine.control.schedule import build_schedule, operating_points
from umm_engine.control.tuning import apply_tuning, tuning_of
from umm_engine.model.dynamics import Model
from umm_engine.model.params import table1

pytestmark = pytest.mark.xdist_group("designs")  # one worker: the module shares one design process (pytest -n)


@pytest.fixture(scope="module")
def designer():
    d = Designer(table1())
    try:
        yield d
    finally:
        d.close()


def test_a_schedule_built_in_the_worker_is_the_one_built_here(designer) -> None:
    pre = get_preset("mpc-pi", "ours")
    model = Model(table1())
    here = build_schedule("mpc-pi", model, pre, pre.policy, ops=operating_points(model, pre.policy))
    there, problems = designer.build("mpc-pi", pre, pre.policy)
    assert problems == []  # no constrained check for an unconstrained law
    assert there.name == "mpc-pi" and there.preset == pre
    np.testing.assert_allclose(there.p, here.p)
    np.testing.assert_allclose(there.Kx, here.Kx, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(there.rho, here.rho, rtol=1e-12)
    # a retune reuses the worker's operating points and returns the new design
    slower = apply_tuning(pre, {"R": [10.0 * r for r in tuning_of(pre)["R"]]})
    retuned, _ = designer.build("mpc-pi", slower, pre.policy)
    assert not np.allclose(retuned.Kx, here.Kx)


def test_an_ill_posed_design_is_a_value_error_and_the_worker_lives_on(designer) -> None:
    pre = get_preset("mpc-pi", "ours")
    with pytest.raises(ValueError):
        designer.build("mpc-pi", pre, "no-such-policy")
    assert designer.build("mpc-pi", pre, pre.policy)[0].stable
