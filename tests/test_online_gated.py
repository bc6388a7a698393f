"""The gated online back-end: one API, one id convention, `remove_constraint` (§5 in the loop)."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from streams import feed_keyframes

from linslam import SE2, GatedBackEnd, InputError, OnlineBackEnd, PoseGraph
from linslam.graph import EdgeKind
from linslam.outliers import Verdict
from linslam.synthetic import synthetic_graph

README = Path(__file__).resolve().parents[1] / "README.md"


def feed(backend, graph: PoseGraph, skip: frozenset[int] = frozenset()) -> dict[int, int]:
    """Stream `graph` through `backend` (reading the estimate after every keyframe, as a
    front-end does), leaving out the graph edges in `skip`; returns graph edge -> id."""
    ids: dict[int, int] = {}
    for _ in feed_keyframes(backend, graph, skip, ids):
        backend.estimate()
    return ids


def anisotropic_graph(seed: int) -> PoseGraph:
    """A noisy synthetic chain with loops, translation information anisotropic and rotated."""
    graph = synthetic_graph(120, seed=seed, noise=True, max_loops=40).graph
    rng = np.random.default_rng(seed)
    angle = rng.uniform(0, np.pi, graph.num_edges)
    c, s = np.cos(angle), np.sin(angle)
    R = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)
    info = graph.information.copy()
    scale = np.stack([rng.uniform(100, 400, len(c)), rng.uniform(400, 2000, len(c))], -1)
    info[:, :2, :2] = R @ (scale[:, :, None] * np.eye(2)) @ R.transpose(0, 2, 1)
    info[:, :2, 2] = info[:, 2, :2] = 0.0
    ids = graph.node_ids
    return PoseGraph.from_edges(
        ids, ids[graph.edge_i], ids[graph.edge_k], graph.T_ik, information=info, kind=graph.kind
    )


@pytest.mark.parametrize("seed", [4, 5])
def test_removing_an_admitted_closure_equals_never_having_added_it(seed):
    graph = anisotropic_graph(seed)
    loops = np.flatnonzero(graph.kind == EdgeKind.LOOP)
    removed = int(loops[len(loops) // 2])
    gated = GatedBackEnd("linear", None)
    ids = feed(gated, graph)
    closure = gated.closures[[c.id for c in gated.closures].index(ids[removed])]
    assert closure.in_solver
    gated.remove_constraint(ids[removed])
    never = GatedBackEnd("linear", None)
    feed(never, graph, skip=frozenset({removed}))
    assert gated.rebuilds == 1 and not closure.in_solver and closure.removed
    difference = np.abs(gated.estimate(exact=True) - never.estimate(exact=True)).max()
    assert difference < 3e-11  # measured 1.0e-11 (round-off: one system, another order)
    # and the closure made a difference: removing it is not a no-op
    kept = GatedBackEnd("linear", None)
    feed(kept, graph)
    assert np.abs(kept.estimate(exact=True) - never.estimate(exact=True)).max() > 1e-6


def test_with_the_gate_a_removed_closure_stays_out_and_the_rest_is_the_admitted_graph():
    graph = anisotropic_graph(6)
    gated = GatedBackEnd()  # the §5 gate with its default options
    ids = feed(gated, graph)
    admitted = [c for c in gated.closures if c.in_solver]
    assert len(admitted) >= 0.9 * len(gated.closures)  # a clean graph: nearly all admitted
    target = admitted[len(admitted) // 2]
    gated.remove_constraint(target.id)
    gated.remove_constraint(target.id)  # twice: nothing more happens
    gated.finish()  # later revisions never bring it back
    assert target.removed and not target.in_solver and gated.rebuilds == 1
    assert gated.filter is not None and not gated.filter._sg.usable.view[target.id]
    # The estimate is that of a back-end given exactly the closures still in the solver.
    fresh = OnlineBackEnd()
    for_ids = {ids[e]: e for e in ids}
    in_solver = {for_ids[c.id] for c in gated.closures if c.in_solver}
    feed(fresh, graph, skip=frozenset(set(ids) - in_solver))
    difference = np.abs(gated.estimate(exact=True) - fresh.estimate(exact=True)).max()
    assert difference < 3e-11  # measured 7.8e-12


def test_constraint_ids_are_arrival_numbers_odometry_included():
    graph = synthetic_graph(60, seed=2, noise=True, max_loops=15).graph
    gated = GatedBackEnd()
    ids = feed(gated, graph)
    received = gated.graph()
    assert received.num_edges == gated.num_constraints == graph.num_edges
    for e, c in ids.items():  # the id is the edge index of the graph received
        assert received.edge_i[c] == graph.edge_i[e] and received.edge_k[c] == graph.edge_k[e]
        np.testing.assert_allclose(received.T_ik[c], graph.T_ik[e], atol=1e-12)
        assert gated.verdict(c) == gated.filter.verdict(c)  # and the filter's edge number
    plain = OnlineBackEnd()
    assert feed(plain, graph) == ids  # OnlineBackEnd numbers constraints the same way


def test_bad_removals_and_inputs_are_refused_with_a_clear_error():
    gated = GatedBackEnd()
    gated.add_keyframe(SE2(), np.eye(3))
    gated.add_keyframe(SE2(1.0, 0.0, 0.0), np.eye(3))
    gated.add_keyframe([1.0, 0.0, 0.1], np.eye(3))  # three numbers work too
    c = gated.add_constraint(0, 2, SE2(2.0, 0.0, 0.1), np.eye(3))
    assert c == 2 and gated.verdict(0) == Verdict.ADMITTED  # odometry: trusted
    with pytest.raises(InputError, match="odometry: the chain cannot lose a link"):
        gated.remove_constraint(0)
    with pytest.raises(InputError, match="not one of the 3 constraints"):
        gated.remove_constraint(7)
    with pytest.raises(InputError, match="both keyframes must exist"):
        gated.add_constraint(0, 9, SE2(), np.eye(3))
    with pytest.raises(InputError, match="positive definite"):
        gated.add_constraint(0, 1, SE2(), np.diag([1.0, 1.0, 0.0]))
    with pytest.raises(InputError, match="finite"):
        gated.add_constraint(0, 1, [np.nan, 0.0, 0.0], np.eye(3))


def test_the_readme_example_runs_and_rejects_the_wrong_closure(capsys):
    text = README.read_text()
    block = re.search(r"<!-- example: gated -->\n```python\n(.*?)```", text, re.S)
    assert block is not None, "the README's gated back-end example is missing"
    exec(compile(block.group(1), "README.md", "exec"), {})
    printed = capsys.readouterr().out
    assert printed.startswith("REJECTED") and printed.count("ADMITTED") == 10
