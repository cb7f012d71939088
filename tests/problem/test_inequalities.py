"""Inequality components g <= 0: values, partial Jacobians against central differences, defaults, bad input."""

import math

import numpy as np
import pinocchio as pin
import pytest

from idmpc import planar_arm
from idmpc.formulation import InverseDynamicsFormulation
from idmpc.problem import (
    Cost,
    FrictionCone,
    Horizon,
    Inequality,
    JointPositionLimits,
    JointVelocityLimits,
    LinearInequality,
    PointContact,
    Problem,
    SurfaceContact,
    TorqueLimits,
    quadratic_problem,
    vectorized,
)
from idmpc.robot import library
from idmpc.solver import CGMRES, NewtonRiccati
from idmpc.utils import numdiff
from tests.formulation.test_contacts import OFFSET, contact_robot

VARS = ("q", "v", "a", "u", "f")


def _problem(robot, inequalities, contacts=()):
    return Problem(robot, Cost().velocity(0.1), Cost(terminal=True).velocity(0.1), Horizon(N=3, Tf=0.3, alpha=None),
                   contacts=list(contacts), inequalities=inequalities)


def _contact_problem(inequalities):
    """The floating two-link arm with two point contacts (f of size 6)."""
    return _problem(contact_robot(), inequalities, [PointContact("tip", offset=[0.01, 0.02, 0.03]),
                                                    PointContact("corner")])


def _inputs(robot, nf, rng, K=3):
    m = robot.model
    Q = np.array([pin.randomConfiguration(m, -np.ones(m.nq), np.ones(m.nq)) for _ in range(K)])
    V, A, U = (rng.standard_normal((K, m.nv)) for _ in range(3))
    F = 5.0 * rng.standard_normal((K, nf))
    F[:, 2::3] += 10.0  # mostly positive normal forces: both sides of the cone rows are exercised
    return rng.uniform(0.0, 1.0, K), Q, V, A, U, F


def _assert_partials_match_central_differences(g, robot, t, Q, V, A, U, F):
    """Every block of calc_diff against central differences of calc at each stage (q through pin.integrate)."""
    J = g.calc_diff(t, Q, V, A, U, F)
    assert set(J) == set(VARS)
    X = dict(zip(VARS, (Q, V, A, U, F)))
    for i in range(len(A)):
        for x in VARS:
            if X[x].shape[1] == 0:  # f without contacts
                assert J[x] is None
                continue

            def fun(y, x=x, i=i):
                args = {k: X[k][i:i + 1] for k in VARS}
                args[x] = y[None]
                return g.calc(t[i:i + 1], *(args[k] for k in VARS))[0]

            num = numdiff(fun, X[x][i], model=robot.model if x == "q" else None)
            got = np.zeros_like(num) if J[x] is None else J[x][i]
            assert got.shape == (g.dim, X[x].shape[1] if x != "q" else robot.nv)
            np.testing.assert_allclose(got, num, atol=1e-7 * max(1.0, np.abs(num).max()), err_msg=f"{g.name} d/d{x}")
            if x not in g.variables:
                assert J[x] is None, f"{g.name}: a block for {x}, not among its variables"


def _tip_height():
    """A user inequality on q (tangent space) and u: the tip above z = -0.5, and u_1 + u_2 <= 3."""
    robot = contact_robot()
    model, data = robot.model, robot.create_data()
    fid = model.getFrameId("tip")

    def fun(t, q, v, a, u, f):
        pin.framesForwardKinematics(model, data, q)
        return np.array([-0.5 - data.oMf[fid].translation[2], u[6] + u[7] - 3.0 - t])

    def jac(t, q, v, a, u, f):
        pin.computeJointJacobians(model, data, q)
        pin.framesForwardKinematics(model, data, q)
        Jz = pin.getFrameJacobian(model, data, fid, pin.LOCAL_WORLD_ALIGNED)[2]
        Ju = np.zeros((2, robot.nv))
        Ju[1, 6:8] = 1.0
        return {"q": np.vstack([-Jz, np.zeros(robot.nv)]), "u": Ju}

    return Inequality(fun, jac, variables=("q", "u"), name="tip_height")


@vectorized
def _speed_fun(t, q, v, a, u, f):
    return np.stack([v[:, 6] ** 2 + a[:, 7] * f[:, 2] - 4.0, -f[:, 5] + t], axis=1)


def _speed_jac(t, q, v, a, u, f):
    K = len(t)
    Jv, Ja, Jf = np.zeros((K, 2, 8)), np.zeros((K, 2, 8)), np.zeros((K, 2, 6))
    Jv[:, 0, 6] = 2 * v[:, 6]
    Ja[:, 0, 7] = f[:, 2]
    Jf[:, 0, 2] = a[:, 7]
    Jf[:, 1, 5] = -1.0
    return {"v": Jv, "a": Ja, "f": Jf}


COMPONENTS = {
    "torque": lambda: TorqueLimits(limit=[2.0, 3.0]),
    "torque-lower-upper": lambda: TorqueLimits(["j2"], lower=-1.0, upper=np.inf),
    "velocity": lambda: JointVelocityLimits(["j1", "j2"], lower=[-1.0, -2.0], upper=[1.5, np.inf]),
    "position": lambda: JointPositionLimits(lower=[-0.3, -np.inf], upper=[0.4, 0.8]),
    "pyramid-4": lambda: FrictionCone(0.7, min_normal_force=2.0),
    "pyramid-6": lambda: FrictionCone([0.5, 0.9], ["corner", "tip"], facets=6),
    "exact": lambda: FrictionCone(0.6, cone="exact", min_normal_force=1.0),
    "exact-tilted": lambda: FrictionCone(0.6, cone="exact", normal=[0.3, -0.2, 1.0]),
    "exact-reordered": lambda: FrictionCone([0.5, 0.8], ["corner", "tip"], cone="exact"),
    "user": _tip_height,
    "user-vectorized": lambda: Inequality(_speed_fun, vectorized(_speed_jac), variables=("v", "a", "f"),
                                          name="speed"),
    "linear": lambda: LinearInequality(Av=np.ones((2, 8)), Au=np.arange(16.0).reshape(2, 8),
                                       Af=np.eye(2, 6), b=[1.0, 2.0]),
}


@pytest.mark.parametrize("which", list(COMPONENTS))
def test_partial_jacobians_match_central_differences(which, rng):
    """On a floating base with two point contacts: every block, q in the tangent space."""
    g = COMPONENTS[which]()
    problem = _contact_problem([g])
    assert problem.n_inequalities == g.dim > 0
    robot = problem.robot
    _assert_partials_match_central_differences(g, robot, *_inputs(robot, problem.n_contact, rng))


def test_linear_inequality_on_q_of_a_vector_space_robot(rng):
    r = planar_arm(3)
    g = LinearInequality(Aq=rng.standard_normal((2, 3)), Aa=rng.standard_normal((2, 3)),
                         b=lambda t: np.array([t, 1.0]), name="lin")
    _problem(r, [g])
    t, Q, V, A, U, F = _inputs(r, 0, rng)
    _assert_partials_match_central_differences(g, r, t, Q, V, A, U, F)
    np.testing.assert_allclose(g.calc(t, Q, V, A, U, F),
                               Q @ g.A["q"].T + A @ g.A["a"].T - np.stack([t, np.ones(3)], axis=1))


def test_box_values_and_row_order():
    """Rows: value - upper for each finite upper bound, then lower - value for each finite lower bound."""
    r = planar_arm(3, passive=[2])
    g = TorqueLimits(lower=[-1.0, -np.inf], upper=[2.0, 3.0])
    v = JointVelocityLimits(limit=[1.0, np.inf, 2.0])
    p = JointPositionLimits(["joint3"], lower=-0.5, upper=0.25)
    _problem(r, [g, v, p])
    assert g.row_names == ["joint1 upper", "joint2 upper", "joint1 lower"]
    assert v.row_names == ["joint1 upper", "joint3 upper", "joint1 lower", "joint3 lower"]
    q, x, a, u = np.array([[0.1, 0.2, 0.5]]), np.array([[0.5, 9.0, -3.0]]), np.zeros((1, 3)), np.array([[1.5, 4.0, 0.0]])
    f = np.zeros((1, 0))
    np.testing.assert_allclose(g.calc(0.0, q, x, a, u, f), [[1.5 - 2.0, 4.0 - 3.0, -1.0 - 1.5]])
    np.testing.assert_allclose(v.calc(0.0, q, x, a, u, f), [[0.5 - 1.0, -3.0 - 2.0, -1.0 - 0.5, -2.0 + 3.0]])
    np.testing.assert_allclose(p.calc(0.0, q, x, a, u, f), [[0.5 - 0.25, -0.5 - 0.5]])


def test_position_limits_read_the_coordinate_and_differentiate_the_tangent_dof(rng):
    """On a free flyer, joint j1's coordinate is q[7] and its tangent dof is column 6."""
    robot = contact_robot()
    g = JointPositionLimits(["j1"], lower=-0.2, upper=0.3)
    _problem(robot, [g])
    t, Q, V, A, U, F = _inputs(robot, 0, rng)
    np.testing.assert_allclose(g.calc(t, Q, V, A, U, F), np.stack([Q[:, 7] - 0.3, -0.2 - Q[:, 7]], axis=1))
    J = g.calc_diff(t, Q, V, A, U, F)["q"]
    expected = np.zeros((2, 8))
    expected[:, 6] = [1.0, -1.0]
    assert np.array_equal(J[0], expected)


def test_friction_cone_values():
    robot = contact_robot()
    pyr = FrictionCone(0.5, ["tip"], min_normal_force=1.0, name="pyr")
    ex = FrictionCone(0.5, ["tip"], cone="exact", min_normal_force=1.0, name="ex")
    _problem(robot, [pyr, ex], [PointContact("tip"), PointContact("corner")])
    assert pyr.dim == 5 and ex.dim == 2
    assert ex.row_names == ["tip normal force", "tip cone"]
    f = np.array([[0.3, -0.4, 2.0, 9.0, 9.0, -9.0]])  # only the tip's force (the first 3) enters
    z = np.zeros((1, robot.nv))
    np.testing.assert_allclose(ex.calc(0.0, None, z, z, z, f), [[1.0 - 2.0, 0.5 - 0.5 * 2.0]])
    gp = pyr.calc(0.0, None, z, z, z, f)[0]
    assert gp[0] == pytest.approx(-1.0)
    # 4 facets, inscribed: |f_t| components against mu f_n cos(pi/4), along +-t1, +-t2
    assert sorted(np.round(gp[1:] + 0.5 * 2.0 * math.cos(math.pi / 4), 12)) == sorted([0.3, -0.3, 0.4, -0.4])


def test_pyramid_is_inscribed_in_the_exact_cone(rng):
    """Every force the pyramid admits is in the exact cone; the cone admits some the pyramid cuts off."""
    robot = contact_robot()
    for facets in (3, 4, 8):
        pyr = FrictionCone(0.8, facets=facets, normal=[0.1, 0.2, 1.0], name="p")
        ex = FrictionCone(0.8, cone="exact", normal=[0.1, 0.2, 1.0], name="e")
        _problem(robot, [pyr, ex], [PointContact("tip"), PointContact("corner")])
        F = rng.standard_normal((4000, 6)) + [0, 0, 1.5, 0, 0, 1.5]
        z = np.zeros((len(F), robot.nv))
        in_pyr = (pyr.calc(0.0, None, z, z, z, F).reshape(len(F), 2, -1) <= 0).all(axis=2)
        in_cone = (ex.calc(0.0, None, z, z, z, F).reshape(len(F), 2, -1) <= 0).all(axis=2)
        assert in_pyr.sum() > 100
        assert np.all(in_cone[in_pyr])
        assert (in_cone & ~in_pyr).sum() > 0


def test_exact_cone_subgradient_at_zero_tangential_force():
    robot = contact_robot()
    ex = FrictionCone(0.5, ["tip"], cone="exact")
    _problem(robot, [ex], [PointContact("tip")])
    z = np.zeros((1, robot.nv))
    J = ex.calc_diff(0.0, None, z, z, z, np.array([[0.0, 0.0, 3.0]]))["f"][0]
    np.testing.assert_array_equal(J, [[0, 0, -1.0], [0, 0, -0.5]])
    assert np.all(np.isfinite(J))


def test_defaults_from_the_urdf():
    """ANYmal: effort 80 N m, velocity 15 rad/s and +-9.42 rad on its 12 leg joints; the base has none."""
    robot = library.load("anymal")
    tl, vl, pl = TorqueLimits(), JointVelocityLimits(), JointPositionLimits()
    _problem(robot, [tl, vl, pl])
    assert tl.dim == vl.dim == pl.dim == 24
    np.testing.assert_array_equal(tl._bu, np.full(12, 80.0))
    np.testing.assert_array_equal(tl._bl, np.full(12, -80.0))
    np.testing.assert_array_equal(vl._bu, np.full(12, 15.0))
    np.testing.assert_array_equal(pl._bu, np.full(12, 9.42))
    assert list(tl._iu) == list(range(6, 18)) and list(pl._iu) == list(range(7, 19))  # dofs; coordinates
    assert tl.row_names[0] == f"{robot.model.names[2]} upper"


def test_only_finite_limits_get_rows():
    model = planar_arm(3).model.copy()
    model.effortLimit = np.array([5.0, 0.0, 1e308])  # 0 and DBL_MAX: "no limit" in a URDF
    model.upperPositionLimit = np.array([1.0, 1e308, 2.0])
    model.lowerPositionLimit = np.array([-1.0, -1e308, -np.inf])
    from idmpc import Robot

    r = Robot(model)
    tl, pl = TorqueLimits(), JointPositionLimits()
    _problem(r, [tl, pl])
    assert tl.row_names == ["joint1 upper", "joint1 lower"]
    assert pl.row_names == ["joint1 upper", "joint3 upper", "joint1 lower"]


# ------------------------------------------------------------------------------------------- bad input
def _bind_error(g, match, robot=None, contacts=None, exc=ValueError):
    robot = robot or contact_robot()
    if contacts is None:
        contacts = [PointContact("tip"), PointContact("corner")]
    with pytest.raises(exc, match=match):
        _problem(robot, [g], contacts)


@pytest.mark.parametrize("mu", [0.0, -0.3, float("nan"), float("inf"), [[0.5]], True, "high", None])
def test_friction_cone_rejects_bad_mu(mu):
    with pytest.raises(ValueError, match="mu must be a positive finite number"):
        FrictionCone(mu)


def test_friction_cone_bad_input():
    _bind_error(FrictionCone([0.5, 0.6, 0.7]), r"mu must be a number or have shape \(2,\)")
    _bind_error(FrictionCone(0.5, ["tip", "heel"]), "unknown contact 'heel'; contacts of the problem: tip, corner")
    _bind_error(FrictionCone(0.5, ["tip", "tip"]), "'tip' is listed twice")
    _bind_error(FrictionCone(0.5, []), "contacts is empty")
    _bind_error(FrictionCone(0.5), "the problem has no point contacts", contacts=[])
    _bind_error(FrictionCone(0.5, ["tip"]), "'tip' is a surface contact; friction cones are on point contacts",
                contacts=[SurfaceContact("tip", offset=OFFSET)])
    with pytest.raises(ValueError, match="facets >= 3"):
        FrictionCone(0.5, facets=2)
    with pytest.raises(ValueError, match="cone must be 'pyramid' or 'exact'"):
        FrictionCone(0.5, cone="soc")
    with pytest.raises(ValueError, match="min_normal_force must be >= 0"):
        FrictionCone(0.5, min_normal_force=-1.0)
    with pytest.raises(ValueError, match="min_normal_force must be finite"):
        FrictionCone(0.5, min_normal_force=float("nan"))
    with pytest.raises(ValueError, match="normal must be a nonzero finite 3-vector"):
        FrictionCone(0.5, normal=[0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match="normal must be a nonzero finite 3-vector"):
        FrictionCone(0.5, normal=[0.0, np.nan, 1.0])


def test_box_limits_bad_input():
    arm = planar_arm(3, passive=[2])
    _bind_error(TorqueLimits(), "robot 'arm3' has no effort limits .* give limit=", robot=arm, contacts=[])
    _bind_error(JointPositionLimits(), "no finite position limit", robot=arm, contacts=[])
    _bind_error(TorqueLimits(["joint3"], limit=1.0), "joint 'joint3' is passive", robot=arm, contacts=[])
    _bind_error(TorqueLimits(["elbow"], limit=1.0), "unknown joint 'elbow'", robot=arm, contacts=[])
    _bind_error(TorqueLimits(limit=[1.0, 2.0, 3.0]), r"limit must be a number or have shape \(2,\)", robot=arm,
                contacts=[])
    _bind_error(TorqueLimits(limit=[1.0, np.nan]), "limit contains NaN", robot=arm, contacts=[])
    _bind_error(TorqueLimits(limit=[1.0, -2.0]), "limit must be positive", robot=arm, contacts=[])
    _bind_error(JointVelocityLimits(upper=[1.0, 1.0, np.nan]), "upper contains NaN", robot=arm, contacts=[])
    _bind_error(JointPositionLimits(lower=[0.0, 1.0, 0.0], upper=0.5),
                r"the lower limit must be below the upper, not at joint2 \(1.0 >= 0.5\)", robot=arm, contacts=[])
    _bind_error(TorqueLimits(lower=[-1.0, 2.0], upper=2.0), r"not at joint2 \(2.0 >= 2.0\)", robot=arm, contacts=[])
    _bind_error(JointPositionLimits(["root"], lower=-1.0, upper=1.0), "joint 'root' has nq = 7, nv = 6")
    with pytest.raises(ValueError, match="either limit .* or lower/upper, not both"):
        TorqueLimits(limit=1.0, upper=2.0)


def test_linear_inequality_bad_input():
    with pytest.raises(ValueError, match="needs at least one of Aq, Av, Aa, Au, Af"):
        LinearInequality()
    with pytest.raises(ValueError, match="same number of rows"):
        LinearInequality(Av=np.eye(8), Aa=np.eye(2, 8))
    with pytest.raises(ValueError, match="Au contains NaN or inf"):
        LinearInequality(Au=np.full((1, 8), np.nan))
    _bind_error(LinearInequality(Af=np.eye(2, 5)), "Af must have 6 columns, got 5")
    _bind_error(LinearInequality(Aq=np.eye(2, 8)), "a linear inequality on q needs a vector-space robot")
    _bind_error(LinearInequality(Av=np.eye(2, 8), b=[1.0]), r"b must have shape \(2,\), got \(1,\)")
    _bind_error(LinearInequality(Av=np.eye(2, 8), b=[1.0, np.nan]), "b contains NaN")
    _bind_error(LinearInequality(Av=np.eye(2, 8), b=lambda t: np.zeros(3)), r"b\(t\) must return shape \(2,\)")


def test_user_inequality_bad_input(rng):
    z8 = np.zeros((1, 8))

    def ok(t, q, v, a, u, f):
        return v[:2]

    def jac_ok(t, q, v, a, u, f):
        return {"v": np.eye(2, 8)}

    with pytest.raises(ValueError, match="variables must be a nonempty subset"):
        Inequality(ok, jac_ok, variables=("x",))
    with pytest.raises(TypeError, match="fun and jac must be callables"):
        Inequality(ok, None, variables="v")
    _bind_error(Inequality(lambda *a: np.zeros((2, 2)), jac_ok, "v"), r"fun must return a 1-D array \(m,\)")
    _bind_error(Inequality(lambda *a: np.zeros(0), jac_ok, "v"), "fun returned no rows")
    _bind_error(Inequality(ok, lambda *a: {"v": np.eye(3, 8)}, "v"), r"the Jacobian in v must have shape \(2, 8\)")
    _bind_error(Inequality(ok, lambda *a: {"v": np.eye(2, 8), "a": np.eye(2, 8)}, "v"),
                r"jac returned blocks for \['a'\], not in variables")
    _bind_error(Inequality(ok, lambda *a: np.eye(2, 8), "v"), "jac must return a dict", exc=TypeError)
    _bind_error(Inequality(ok, jac_ok, ("v", "f")), "depends on f but the problem has no contacts", contacts=[])
    _bind_error(Inequality(vectorized(lambda t, *a: np.zeros(2)), jac_ok, "v"),
                r"a vectorized fun must return shape \(K, m\)")
    g = Inequality(lambda t, q, v, a, u, f: v[:2] + (np.nan if t == 0.5 else 0.0), jac_ok, "v", name="pole")
    robot = contact_robot()
    _problem(robot, [g])
    Q = np.tile(pin.neutral(robot.model), (2, 1))
    with pytest.raises(ValueError, match="pole: fun returned NaN or inf at t = 0.5"):
        g.calc(np.array([0.1, 0.5]), Q, np.zeros((2, 8)), z8.repeat(2, 0), z8.repeat(2, 0), np.zeros((2, 0)))
    g = Inequality(ok, lambda t, q, v, a, u, f: {"v": np.full((2, 8), np.nan) if t > 0 else np.eye(2, 8)}, "v")
    _problem(contact_robot(), [g])
    with pytest.raises(ValueError, match="the Jacobian in v contains NaN or inf"):
        g.calc_diff(np.array([1.0]), Q[:1], z8, z8, z8, np.zeros((1, 0)))


def test_problem_validates_its_inequalities():
    robot = contact_robot()
    with pytest.raises(TypeError, match="inequalities must be inequality components .* got CostTerm"):
        _problem(robot, [Cost().velocity(1.0).terms[0]])
    with pytest.raises(TypeError, match="wrap it in a list"):
        _problem(robot, TorqueLimits(limit=1.0))
    with pytest.raises(ValueError, match="two inequalities are named 'torque_limits'"):
        _problem(robot, [TorqueLimits(limit=1.0), TorqueLimits(["j1"], limit=2.0)])
    g = TorqueLimits(limit=1.0)
    with pytest.raises(ValueError, match="inequality 'torque_limits' is listed twice"):
        _problem(robot, [g, g])
    p = _problem(robot, [TorqueLimits(limit=1.0), JointVelocityLimits(limit=2.0, name="v")])
    assert p.n_inequalities == 4 + 4
    assert _problem(robot, []).n_inequalities == 0


def test_solvers_refuse_inequalities_rather_than_ignore_them():
    r = planar_arm(2)
    base = quadratic_problem(r, np.zeros(2), 1.0, 0.1, 0.01, 1e-3, Horizon(N=4, Tf=0.5, alpha=None))
    p = quadratic_problem(r, np.zeros(2), 1.0, 0.1, 0.01, 1e-3, Horizon(N=4, Tf=0.5, alpha=None),
                          inequalities=[TorqueLimits(limit=5.0)])
    assert p.n_inequalities == 4
    with pytest.raises(NotImplementedError, match=r"C/GMRES does not take inequality constraints \(the problem has "
                                                  r"torque_limits\)"):
        CGMRES(InverseDynamicsFormulation(p))
    # NewtonRiccati takes them (its interior-point method, tests/solver/newton/test_interior_point.py)
    assert NewtonRiccati(p)._ipm.m == 4
    pytest.importorskip("cyipopt")
    from idmpc.solver.ipopt import IpoptMPC

    IpoptMPC(p)  # torque limits are the NLP's variable bounds; a component it cannot express is refused
    user = quadratic_problem(r, np.zeros(2), 1.0, 0.1, 0.01, 1e-3, Horizon(N=4, Tf=0.5, alpha=None),
                             inequalities=[LinearInequality(Av=np.eye(2), b=np.ones(2))])
    with pytest.raises(NotImplementedError, match="IpoptMPC: the inequality 'linear_inequality' "
                                                  r"\(LinearInequality\) is not supported"):
        IpoptMPC(user)
    # the same problem without inequalities builds
    CGMRES(InverseDynamicsFormulation(base))
    NewtonRiccati(base)
