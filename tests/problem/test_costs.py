import numpy as np
import pinocchio as pin
import pytest

from idmpc import planar_arm
from idmpc.problem import Cost, CostTerm, Horizon, Problem
from idmpc.utils import numdiff
from tests.conftest import floating_arm

TOL = 1e-7  # central differences, eps = 1e-6, on O(1) quantities


@pytest.mark.parametrize("weight", [2.0, np.array([1.0, 2.0, 3.0]), np.array([[2.0, 0.5, 0], [0.5, 1.0, 0], [0, 0, 3.0]])])
def test_euclidean_term_value_and_gradient(weight, rng):
    r = planar_arm(3)
    term = CostTerm("v", weight, reference=np.array([0.1, -0.2, 0.3])).bind(r, 3)
    x = rng.standard_normal((5, 3))
    g = term.gradient(x, term.reference(np.zeros(5)))
    for k in range(5):
        num = numdiff(lambda y: term.value(y[None], term.reference(np.zeros(1)))[0], x[k])
        assert np.allclose(g[k], num, atol=TOL)


def test_time_varying_reference():
    r = planar_arm(2)
    term = CostTerm("q", 1.0, reference=lambda t: np.array([np.sin(t), t])).bind(r, 2)
    refs = term.reference(np.array([0.0, 1.0]))
    assert refs.shape == (2, 2) and np.allclose(refs[1], [np.sin(1.0), 1.0])


@pytest.mark.parametrize("mode", ["difference", "coordinates"])
def test_lie_group_configuration_gradient(mode, rng):
    r = floating_arm(2)
    qref = pin.randomConfiguration(r.model, -np.ones(r.nq), np.ones(r.nq))
    w = np.arange(1, (r.nv if mode == "difference" else r.nq) + 1, dtype=float)
    term = CostTerm("q", w, reference=qref, mode=mode).bind(r, r.nv)
    q = np.array([pin.randomConfiguration(r.model, -np.ones(r.nq), np.ones(r.nq)) for _ in range(3)])
    g = term.gradient(q, term.reference(np.zeros(3)))
    assert g.shape == (3, r.nv)
    for k in range(3):
        num = numdiff(lambda y: term.value(y[None], qref)[0], q[k], model=r.model)
        assert np.allclose(g[k], num, atol=1e-6)


@pytest.mark.parametrize("weight, message", [(np.ones(2), "3 entries"), (np.ones((2, 2)), "3x3"),
                                             (-np.ones(3), "nonnegative"), (np.array([[1, 2, 0], [0, 1, 0], [0, 0, 1.0]]), "symmetric"),
                                             (np.nan, "NaN")])
def test_bad_weights(weight, message):
    with pytest.raises(ValueError, match=message):
        CostTerm("a", weight).bind(planar_arm(3), 3)


def test_bad_reference_shape_and_terminal_terms():
    with pytest.raises(ValueError, match=r"reference must have shape \(3,\)"):
        CostTerm("q", 1.0, reference=np.zeros(2)).bind(planar_arm(3), 3)
    with pytest.raises(ValueError, match="terminal cost"):
        Cost(terminal=True).acceleration(1.0)
    with pytest.raises(ValueError, match="unknown cost variable"):
        CostTerm("w", 1.0)
    with pytest.raises(ValueError, match="contact forces need contacts"):
        Problem(planar_arm(2), Cost().contact_force(1.0), Cost(terminal=True), Horizon())


@pytest.mark.parametrize("kwargs, message", [({"N": 0}, "N must be an integer >= 1"), ({"Tf": 0.0}, "Tf must be a positive number"),
                                             ({"Tf": -1.0}, "Tf must be a positive number"), ({"alpha": -1.0}, "alpha")])
def test_bad_horizon(kwargs, message):
    with pytest.raises(ValueError, match=message):
        Horizon(**kwargs)


def test_horizon_length():
    h = Horizon(N=10, Tf=1.5, alpha=1.0)
    assert h.length(0.0) == 0.0
    assert np.isclose(h.length(1.0), 1.5 * (1 - np.exp(-1.0)))
    assert Horizon(alpha=None, Tf=2.0).length(0.0) == 2.0
