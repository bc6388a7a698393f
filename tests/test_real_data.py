"""The four real data sets: χ² of each refine stage against the reference optima (DESIGN.md)."""

import pytest
from shared_data import REFERENCE_CHI2, data_file

from linslam import read_g2o, solve


@pytest.fixture(scope="module", params=sorted(REFERENCE_CHI2))
def solved(request):
    graph = read_g2o(data_file(request.param))
    return request.param, solve(graph, refine="gauss-newton")


def test_linear_stage_is_within_1_6_percent_of_the_optimum(solved):
    # Measured with the joint heading correction: intel 1.0053, manhattan 1.00004,
    # city10000 1.00005, kitti_00 1.0004 (the decoupled stages: up to 1.444, kitti_00).
    name, solution = solved
    linear = next(s for s in solution.stages if s.name == "linear")
    assert linear.chi2 <= 1.016 * REFERENCE_CHI2[name]
    # Its first answer passes the noise model's χ² test, so it is not linearised again.
    assert linear.details["consistent"] and linear.details["correction_linearisations"] == 1


def test_gauss_newton_reaches_the_optimum_and_says_it_converged(solved):
    name, solution = solved
    assert solution.chi2 == pytest.approx(REFERENCE_CHI2[name], rel=1e-4)
    polish = solution.stages[-1]
    assert polish.stop_reason == "converged" and polish.details["start"] == "linear"
    assert polish.details["consistency"]["consistent"]  # no restart needed on the dev graphs
