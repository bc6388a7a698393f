"""The four real data sets: χ² of each refine stage against the reference optima (DESIGN.md)."""

import pytest
from shared_data import REFERENCE_CHI2, data_file

from linslam import read_g2o, solve


@pytest.fixture(scope="module", params=sorted(REFERENCE_CHI2))
def solved(request):
    graph = read_g2o(data_file(request.param))
    return request.param, solve(graph, refine="gauss-newton")


def test_linear_stage_is_within_1_6x_of_the_optimum(solved):
    name, solution = solved
    linear = next(s for s in solution.stages if s.name == "linear")
    assert linear.chi2 <= 1.6 * REFERENCE_CHI2[name]


def test_gauss_newton_reaches_the_optimum(solved):
    name, solution = solved
    assert solution.chi2 == pytest.approx(REFERENCE_CHI2[name], rel=1e-4)
