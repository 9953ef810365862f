"""Tension allocation: commanded generalised forces realised by bounded tendon tensions.

The law is checked against a Jacobian of the tendon lengths by finite differences (not the
code's own), numpy's pseudo-inverse and the Karush-Kuhn-Tucker conditions of the
minimum-norm problem; the closed loop with tendon actuation against the torque loop.
"""
import math
import types

import casadi as ca
import numpy as np
import pytest
from sampling import central_diff
from tolerances import EXACT, FD, SIM_POSITION, assert_close

from contirobot_casadi import build_model
from contirobot_casadi.allocation import (DEFAULT_PRETENSION, TensionAllocation, n_tendons,
                                          tendon_groups, tendon_matrix)
from contirobot_casadi.experiments import default_model, run_experiment
from contirobot_casadi.metrics import saturated
from contirobot_casadi.parameters import TendonParams
from contirobot_casadi.robot_files import load_robot


def fd_matrix(model, xi):
    """``B = -(dL/dxi)^T`` (nq, nt) by central differences of the tendon lengths."""
    lengths = model.functions["tendon_lengths_xi"]
    return -central_diff(lambda x: np.array(lengths(x, model.p)).ravel(), xi).T


def random_command(model, rng, scale=1.0):
    """A random pose's ``B`` (by finite differences) and a random command ``tau`` for it."""
    xi = rng.normal(size=model.nq) * 0.6
    return fd_matrix(model, xi), rng.normal(size=model.nq) * 0.02 * scale


def law_of(model):
    """The allocation as a function of a numeric B, so B can come from finite differences."""
    nq, nt = model.nq, n_tendons(model)
    b, tau = ca.SX.sym("B", nq, nt), ca.SX.sym("tau", nq)
    lo, hi = ca.SX.sym("lo", nt), ca.SX.sym("hi", nt)
    f_alloc, f = TensionAllocation().law(b, tau, lo, hi, tendon_groups(model))
    fn = ca.Function("alloc", [b, tau, lo, hi], [f_alloc, f])
    return lambda *a: [np.array(o).ravel() for o in fn(*a)]


@pytest.fixture(scope="module")
def law():
    return law_of(default_model())


@pytest.fixture(scope="module", params=["paper", "single_backbone"])
def robot_law(request):
    """The paper's rods, and a one-backbone robot whose distal tendons run through the
    proximal section (routed tendons couple the groups' lifts)."""
    model = default_model() if request.param == "paper" else \
        build_model(load_robot(request.param))
    return model, law_of(model)


def test_tendon_matrix_is_minus_length_jacobian(rng):
    model = default_model()
    xi_s = ca.SX.sym("xi", model.nq)
    fn = ca.Function("B", [xi_s], [tendon_matrix(model, xi_s, ca.DM(model.p))])
    for _ in range(5):
        xi = rng.normal(size=model.nq) * 0.6
        assert_close(np.array(fn(xi)), fd_matrix(model, xi), FD, "B vs finite differences")


def test_unbounded_is_the_pseudo_inverse(law, rng):
    # Rods (f_min = -inf): the minimum-norm solution B^+ tau, and B f = tau.
    model = default_model()
    nt = n_tendons(model)
    for _ in range(20):
        b, tau = random_command(model, rng)
        f_alloc, f = law(b, tau, -np.inf * np.ones(nt), np.inf * np.ones(nt))
        assert_close(b @ f, tau, EXACT, "B f = tau")
        assert_close(f, np.linalg.lstsq(b, tau, rcond=None)[0], EXACT, "f = lstsq")
        assert_close(f, np.linalg.pinv(b) @ tau, EXACT, "f = pinv tau")
        assert np.array_equal(f, f_alloc)


def test_inactive_bounds_keep_the_minimum_norm_solution(law, rng):
    # Bounds the minimum-norm solution already satisfies change nothing.
    model = default_model()
    nt = n_tendons(model)
    for _ in range(20):
        b, tau = random_command(model, rng)
        f0 = np.linalg.pinv(b) @ tau
        f_alloc, f = law(b, tau, f0 - 0.5, f0 + 0.5)
        assert_close(f, f0, EXACT, "inactive bounds")


def test_pretension_is_the_minimum_norm_feasible_solution(robot_law, rng):
    # Pull-only tendons with pretension: B f = tau to 1e-12, f >= f_min, and f solves
    # min |f|^2 s.t. B f = tau, f >= f_min: the KKT conditions f = B^T nu + mu with
    # mu >= 0 supported on the tendons at f_min.
    model, law = robot_law
    nt = n_tendons(model)
    f_min = np.full(nt, DEFAULT_PRETENSION)
    lifted = 0
    # commands of a size that needs tensions of a few N on this robot
    scale = np.max(np.abs(fd_matrix(model, np.zeros(model.nq)))) / 3e-3
    for _ in range(40):
        b, tau = random_command(model, rng, scale)
        f_alloc, f = law(b, tau, f_min, np.full(nt, np.inf))
        assert_close(f, f_alloc, EXACT, "unsaturated: clipping only round-off")
        assert_close(b @ f, tau, EXACT, "B f = tau")
        assert np.all(f >= f_min - 1e-12), f
        active = np.abs(f - f_min) < 1e-9
        lifted += int(np.any(np.linalg.pinv(b) @ tau < f_min))
        basis = np.hstack([b.T, np.eye(nt)[:, active]])
        coef, *_ = np.linalg.lstsq(basis, f, rcond=None)
        assert_close(basis @ coef, f, 1e-10, "stationarity f = B^T nu + mu")
        assert np.all(coef[model.nq:] >= -1e-10), f"negative multiplier {coef[model.nq:]}"
    assert lifted > 10, "the test must exercise the pretension lift"


def test_clipping_shows_when_bounds_cannot_hold(law, rng):
    model = default_model()
    nt = n_tendons(model)
    xi = rng.normal(size=model.nq) * 0.6
    b = fd_matrix(model, xi)
    tau = np.array([0.05, -0.02, 0.03, 0.01])
    f_alloc, f = law(b, tau, np.zeros(nt), np.full(nt, 1.0))
    assert np.all((f >= 0) & (f <= 1.0))
    assert np.max(np.abs(b @ f - tau)) > 1e-3, "a tight f_max must leave tau unrealised"


# ----------------------------------------------------------------------- bad bounds
def _fake_model(kinds):
    xi = ca.SX.sym("xi", 2)
    lengths = ca.Function("L", [xi, ca.SX.sym("p", 1)], [ca.vertcat(*[xi[0]] * len(kinds))])
    tendons = tuple(TendonParams(angle_deg=0.0, end_section=1, kind=k) for k in kinds)
    return types.SimpleNamespace(functions={"tendon_lengths_xi": lengths},
                                 robot=types.SimpleNamespace(tendons=tendons))


@pytest.mark.parametrize("kw, match", [
    ({"f_min": 2.0, "f_max": 1.0}, "f_min = 2 N is above TensionAllocation.f_max = 1 N"),
    ({"f_min": math.nan}, "f_min must not be NaN"),
    ({"f_max": [1.0, math.nan]}, "f_max must not be NaN"),
    ({"f_min": math.inf}, "f_min must be < inf"),
    ({"f_max": -math.inf}, "f_max must be > -inf"),
    ({"f_min": "1"}, "f_min must be a number"),
    ({"f_max": [[1.0]]}, "f_max must be a number"),
    ({"sweeps": 0}, "sweeps must be a whole number"),
])
def test_bad_bounds_are_one_line_errors(kw, match):
    with pytest.raises(ValueError, match=match) as info:
        TensionAllocation(**kw)
    assert "\n" not in str(info.value)


def test_bounds_per_tendon_are_checked_against_the_robot():
    model = _fake_model(["tendon", "tendon", "rod"])
    lo, hi = TensionAllocation().bounds(model)
    assert lo.tolist() == [DEFAULT_PRETENSION, DEFAULT_PRETENSION, -math.inf]
    assert hi.tolist() == [math.inf] * 3
    with pytest.raises(ValueError, match=r"one entry per tendon \(3\), got 2"):
        TensionAllocation(f_min=(1.0, 2.0)).bounds(model)
    with pytest.raises(ValueError, match=r"f_min\[1\] = 3 N is above .*f_max\[1\] = 2 N"):
        TensionAllocation(f_min=(1.0, 3.0, 0.0), f_max=(5.0, 2.0, 5.0)).bounds(model)
    with pytest.raises(ValueError, match="tendon 2 can only pull"):
        TensionAllocation(f_min=(0.0, -1.0, -1.0)).bounds(model)
    # a rod may push
    assert TensionAllocation(f_min=(0.0, 0.0, -5.0)).bounds(model)[0][2] == -5.0


# ----------------------------------------------------------------------- the closed loop
@pytest.fixture(scope="module")
def runs_b():
    """Experiment B, impedance force control, by torque and by the paper's push-pull rods."""
    kw = {"duration": 2.0}
    return (run_experiment("B", "impedance_force", **kw),
            run_experiment("B", "impedance_force", actuation="tendons", **kw))


@pytest.mark.slow
def test_rods_reproduce_torque_actuation(runs_b):
    torque, tendons = runs_b
    assert torque.tensions is None and "peak_tension_N" not in torque.metrics
    assert np.max(np.abs(tendons.x - torque.x)) < 1e-9, "tip path"
    assert_close(tendons.tau, tendons.tau_command, 1e-12, "unsaturated: tau = tau_c")
    assert tendons.metrics["time_saturated_s"] == 0.0
    assert tendons.metrics["peak_tension_N"] == np.max(tendons.tensions)
    # the logged tau is B f, B from finite differences at the logged pose (paper q)
    model = default_model()
    xi_of = model.functions["xi_from_q"]
    a_of = model.functions["xi_jacobian"]
    for k in (0, len(tendons.t) // 2, -1):
        q = tendons.q[k]
        xi = np.array(xi_of(q, np.zeros(model.nq), model.p)[0]).ravel()
        tau_xi = fd_matrix(model, xi) @ tendons.tensions[k]
        tau_q = np.array(a_of(q, model.p)).T @ tau_xi
        assert_close(tendons.tau[k], tau_q, FD, f"tau = A^T B f at sample {k}")


@pytest.mark.slow
def test_rods_under_the_adaptive_method(runs_b):
    # The adaptive driver integrates the tension-actuated loop like the torque one: the
    # paper's rods (constant B) give the torque run's path, and the fixed-step run's
    # within the adaptive method's accuracy (tests/test_drivers.py runs B at rtol 1e-2).
    kw = {"duration": 2.0, "integrator": "esdirk3", "rtol": 1e-2, "atol": 1e-4}
    torque = run_experiment("B", "impedance_force", **kw)
    tendons = run_experiment("B", "impedance_force", actuation="tendons", **kw)
    assert tendons.meta["method"] == "esdirk3" and tendons.meta["steps"] > 0
    assert np.max(np.abs(tendons.x - torque.x)) < 1e-9, "tip path, rods vs torque"
    assert np.max(np.abs(tendons.x - runs_b[1].x)) < SIM_POSITION, "vs the fixed step"
    assert_close(tendons.tau, tendons.tau_command, 1e-12, "unsaturated: tau = tau_c")
    assert tendons.metrics["peak_tension_N"] == np.max(tendons.tensions)


@pytest.mark.slow
def test_tight_f_max_saturates():
    res = run_experiment("B", "impedance_force", duration=2.0, actuation="tendons", f_max=1.0)
    assert res.metrics["time_saturated_s"] > 0
    assert np.max(res.tensions) <= 1.0 + 1e-12
    assert res.metrics["peak_tension_N"] == np.max(res.tensions)
    sat = saturated(res)
    assert np.max(np.abs(res.tau - res.tau_command)[sat]) > 1e-3
    assert res.meta["f_max"] == [1.0] * 6 and res.meta["f_min"] == [None] * 6
    # the saturated time is the log intervals that end saturated
    assert res.metrics["time_saturated_s"] == pytest.approx(np.sum(sat[1:]) * 0.01)


@pytest.mark.slow
def test_sampled_rods_reproduce_sampled_torque():
    # Sampled control holds the tensions; the paper's rods have a constant B, so the
    # held force is the held torque.
    kw = {"duration": 0.5, "control_rate": 1000.0}
    a = run_experiment("B", "impedance_force", **kw)
    b = run_experiment("B", "impedance_force", actuation="tendons", **kw)
    assert np.max(np.abs(a.x - b.x)) < 1e-9


def test_bounds_need_tendon_actuation():
    with pytest.raises(ValueError, match="need actuation='tendons'"):
        run_experiment("B", "impedance_force", f_max=1.0, duration=0.01)
    with pytest.raises(ValueError, match="SimOptions.actuation must be one of"):
        run_experiment("B", "impedance_force", actuation="cables", duration=0.01)
    with pytest.raises(ValueError, match=r"one entry per tendon \(6\), got 2"):
        run_experiment("B", "impedance_force", actuation="tendons", f_max=(1.0, 2.0),
                       duration=0.01)


@pytest.mark.slow
def test_pull_only_tendons_with_pretension_reproduce_torque_actuation():
    # The field's benchmark robot (one backbone, three pull-only tendons per section, the
    # distal ones through the proximal section): B f = tau_c holds with every tension at
    # or above the 0.1 N pretension, so the run is the torque run; a tight f_max is not.
    model = build_model(load_robot("rao2021"))
    kw = {"model": model, "duration": 2.0}
    torque = run_experiment("B", "impedance_force", **kw)
    tendons = run_experiment("B", "impedance_force", actuation="tendons", **kw)
    assert np.max(np.abs(tendons.x - torque.x)) < 1e-9, "tip path"
    assert np.min(tendons.tensions) >= DEFAULT_PRETENSION - 1e-12
    assert np.any(np.abs(tendons.tensions - DEFAULT_PRETENSION) < 1e-12), "pretension binds"
    assert tendons.metrics["time_saturated_s"] == 0.0
    tight = run_experiment("B", "impedance_force", actuation="tendons", f_max=0.5, **kw)
    assert tight.metrics["time_saturated_s"] > 0 and np.max(tight.tensions) <= 0.5 + 1e-12
    assert np.max(np.abs(tight.x - torque.x)) > 1e-4
