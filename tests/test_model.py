"""The Model as data: named functions with named inputs, identity, read-only parameters."""
import numpy as np
import pytest

from contirobot_casadi import RobotParams, SectionParams, build_model
from contirobot_casadi.parameters import n_params

INPUTS = {"fk": ["q", "p"], "jacobian": ["q", "p"], "jacobian_dot": ["q", "qd", "p"],
          "ik": ["x", "p"], "tendon_lengths": ["q", "p"], "tendon_to_tau": ["q", "f_tendon", "p"],
          "tendon_jacobian": ["q", "p"], "tendon_jacobian_xi": ["xi", "p"],
          "tendon_to_tau_xi": ["xi", "f_tendon", "p"],
          "mass_matrix": ["q", "p"], "coriolis_matrix": ["q", "qd", "p"], "gravity": ["q", "p"],
          "kinetic_energy": ["q", "qd", "p"], "potential_energy": ["q", "p"],
          "forward_dynamics": ["q", "qd", "tau", "f_ext", "p"],
          "inverse_dynamics": ["q", "qd", "qdd", "f_ext", "p"], "default_params": [],
          "bias_xi": ["xi", "xid", "f_ext", "p"],
          "coriolis": ["q", "qd", "p"], "backbone": ["q", "sigma", "p"],
          "xi_from_q": ["q", "qd", "p"], "q_from_xi": ["xi", "xid", "p"], "xi_jacobian": ["q", "p"],
          "fk_xi": ["xi", "p"], "jacobian_xi": ["xi", "p"], "jacobian_dot_xi": ["xi", "xid", "p"],
          "tendon_lengths_xi": ["xi", "p"], "mass_matrix_xi": ["xi", "p"],
          "coriolis_matrix_xi": ["xi", "xid", "p"], "coriolis_xi": ["xi", "xid", "p"],
          "gravity_xi": ["xi", "p"], "kinetic_energy_xi": ["xi", "xid", "p"],
          "potential_energy_xi": ["xi", "p"],
          "forward_dynamics_xi": ["xi", "xid", "tau", "f_ext", "p"],
          "inverse_dynamics_xi": ["xi", "xid", "xidd", "f_ext", "p"],
          "euler_lagrange_xi": ["xi", "xid", "xidd", "p"],
          "dissipative_xi": ["xi", "xid", "f_ext", "p"],
          "inertial_xi": ["xi", "xid", "xidd", "p"],
          "statics": ["f_tendon", "F_tip", "M_tip", "q0", "p"],
          "statics_residual": ["q", "f_tendon", "F_tip", "M_tip", "p"]}


@pytest.mark.parametrize("n", [1, 3])
def test_functions_and_input_names(n):
    model = build_model(RobotParams.uniform(n))
    for name, inputs in INPUTS.items():
        f = model.functions[name]
        assert f.name_in() == inputs, name
        for i, arg in enumerate(inputs):
            size = {"q": 2 * n, "qd": 2 * n, "qdd": 2 * n, "tau": 2 * n, "x": 3 * n,
                    "xi": 2 * n, "xid": 2 * n, "xidd": 2 * n, "sigma": n,
                    "f_ext": 3 * n, "f_tendon": 3 * n, "p": n_params(n), "F_tip": 3,
                    "M_tip": 3, "q0": 2 * n}[arg]
            assert f.numel_in(i) == size, (name, arg)
    assert np.array_equal(np.array(model.functions["default_params"]()["p"]).ravel(), model.p)
    assert set(model.functions) == set(INPUTS)


def test_model_is_immutable_data(model2):
    with pytest.raises(Exception):
        model2.robot = RobotParams.uniform(1)
    with pytest.raises(TypeError):
        model2.functions["fk"] = None
    with pytest.raises(ValueError):
        model2.p[0] = 1.0  # read-only: the robot is the source of truth
    assert model2.structure_id == "n2_d5-5_q6"
    assert model2.fingerprint == build_model(RobotParams.paper()).fingerprint


def test_structure_is_part_of_the_identity():
    a = build_model(RobotParams.paper())
    b = build_model(RobotParams(sections=(SectionParams(n_disks=4), SectionParams())))
    c = build_model(RobotParams.paper(), n_quad=8)
    assert len({a.structure_id, b.structure_id, c.structure_id}) == 3
    assert len({a.fingerprint, b.fingerprint, c.fingerprint}) == 3


def test_kinematics_energy_and_statics_do_not_wait_for_the_dynamics():
    """A 20-section model answers kinematics, V and statics without building the dynamics."""
    import time

    start = time.perf_counter()
    # No gravity: a metre of the default section finds no equilibrium under its own weight.
    model = build_model(RobotParams.uniform(20, gravity=(0.0, 0.0, 0.0)))
    q = np.tile([0.1, 0.3], 20)
    x = model.fk(q)
    model.potential_energy(q)
    model.tendon_lengths(q)
    bent = model.statics(np.r_[1.0, np.zeros(model.n_tendons - 1)])
    elapsed = time.perf_counter() - start
    assert model.functions.built_groups() == ["kinematics", "tendons", "energy", "statics"]
    assert bent[0] > 0
    assert np.isfinite(x).all()
    # Building the dynamics of 8 sections alone takes about a minute; these take seconds.
    assert elapsed < 30.0, elapsed


def test_a_group_built_from_other_groups_builds_them_first():
    """Statics reads the kinematics, tendon and energy groups; asking for it first must not
    wait on itself (a non-re-entrant lock once deadlocked here)."""
    import threading

    model = build_model(RobotParams.uniform(1))
    got = []
    worker = threading.Thread(target=lambda: got.append(model.functions["statics"]), daemon=True)
    worker.start()
    worker.join(timeout=120)
    assert got and got[0].name() == "statics"
    assert set(model.functions.built_groups()) == {"kinematics", "tendons", "energy", "statics"}


def test_function_groups_build_once_under_threads():
    """Many threads asking for one function at once get the same object, built once."""
    from concurrent.futures import ThreadPoolExecutor

    model = build_model(RobotParams.uniform(1))
    assert model.functions.built_groups() == []
    assert "forward_dynamics" in model.functions and len(model.functions) == len(INPUTS)
    with ThreadPoolExecutor(8) as pool:
        got = list(pool.map(lambda _: model.functions["forward_dynamics"], range(16)))
    assert all(f is got[0] for f in got)
    assert model.functions.built_groups() == ["dynamics"]
    with pytest.raises(KeyError):
        model.functions["no_such_function"]
