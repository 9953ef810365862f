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


# ------------------------------------------------------------------ fingerprint
# Model.fingerprint keys compiled loop libraries without building the functions; it must
# change whenever an expression does (never under-key: a shared library would compute the
# wrong robot) and should not change with the runtime values in p (one library per value).

def _serialised(model):
    """Every function's serialised expression but ``default_params``, whose output is the
    robot's ``p`` itself (a constant by design, and no part of a compiled loop)."""
    return {name: model.functions[name].serialize() for name in model.functions
            if name != "default_params"}


def _custom_tendons_robot():
    """Two unlike sections and four tendons of every kind, path, span and radius."""
    from contirobot_casadi.parameters import TendonParams

    secs = (SectionParams(), SectionParams(length=0.04, n_disks=3, pitch_radius=2.5e-3))
    tendons = (TendonParams(angle_deg=0.0, end_section=2),
               TendonParams(angle_deg=120.0, end_section=1, radius=2e-3),
               TendonParams(angle_deg=240.0, start_section=2, end_section=2, kind="rod"),
               TendonParams(angle_deg=45.0, end_section=2, path="arc"))
    return RobotParams(sections=secs, tendons=tendons, name="custom")


def _perturbed_p(robot, rng):
    """``robot``'s p with every entry moved at random, within the fields' validity."""
    names = robot.param_names()
    p = robot.to_vector().copy()
    scale = {"length": (0.7, 1.3), "pitch_radius": (0.5, 1.3)}
    for k, name in enumerate(names):
        field = name.split(".")[-1]
        if name.startswith("gravity"):
            p[k] = rng.normal(0.0, 5.0)
        elif field == "tendon_spacing":
            p[k] = rng.uniform(0.3, 3.0)
        elif field.startswith("damping"):
            p[k] = rng.uniform(1e-4, 1e-2)
        elif field != "disk_polar_inertia":
            p[k] *= rng.uniform(*scale.get(field, (0.5, 2.0)))
    for k, name in enumerate(names):  # a rigid disk: I_p <= 2 I_D of its (new) I_D
        if name.endswith("disk_polar_inertia"):
            p[k] = rng.uniform(0.2, 1.9) * p[names.index(name.replace("polar_", ""))]
    assert np.all(p != robot.to_vector())  # every runtime value differs
    return p


def test_runtime_values_change_neither_the_fingerprint_nor_an_expression(model2, rng):
    """Robots that differ in every runtime field and gravity share the fingerprint, and
    every function serialises byte for byte the same: those fields really live in p."""
    paper = model2.robot
    p = _perturbed_p(paper, rng)
    # The paper's rods follow the new tendon_spacing (tendons=None), as a robot of these
    # sections written down anew would have them.
    moved = RobotParams(sections=paper.with_vector(p).sections, gravity=tuple(p[-3:]),
                        name=paper.name)
    assert moved.has_paper_rods and moved.to_vector().tolist() == p.tolist()
    custom = _custom_tendons_robot()
    pairs = [(model2, build_model(moved)),
             (build_model(custom), build_model(custom.with_vector(_perturbed_p(custom, rng))))]
    for base, other in pairs:
        assert not np.array_equal(base.p, other.p)
        assert other.fingerprint == base.fingerprint
        assert _serialised(other) == _serialised(base)
        assert np.array_equal(np.ravel(other.functions["default_params"]()["p"]), other.p)


def test_every_structural_field_changes_the_fingerprint(model2):
    """Each field that is not in p changes the key (sections, disks, backbones, quadrature,
    subdivisions, the tendons' every field and order, whether the rods are the paper's)."""
    import dataclasses

    from contirobot_casadi.parameters import TendonParams

    paper = model2.robot
    sec = paper.sections[0]
    custom = _custom_tendons_robot()
    t = custom.tendons
    swap = lambda k, **kw: RobotParams(  # noqa: E731 - custom with tendon k changed
        sections=custom.sections, name=custom.name,
        tendons=t[:k] + (dataclasses.replace(t[k], **kw),) + t[k + 1:])
    variants = {
        "n_sections": build_model(RobotParams.uniform(3)),
        "n_disks": build_model(dataclasses.replace(paper, sections=(
            dataclasses.replace(sec, n_disks=4), sec), tendons=None)),
        "n_disks zero": build_model(dataclasses.replace(paper, sections=(
            sec, dataclasses.replace(sec, n_disks=0)), tendons=None)),
        "backbone_count": build_model(dataclasses.replace(paper, sections=(
            sec, dataclasses.replace(sec, backbone_count=1)), tendons=None)),
        "n_quad": build_model(paper, n_quad=7),
        "subdivisions": build_model(paper, subdivisions=5),
        # The same tendons at the old angles: no longer the paper's rods (their angles are
        # then constants, not -j tendon_spacing).
        "paper rods kept at another tendon_spacing": build_model(paper.with_vector(
            np.where(np.char.endswith(paper.param_names(), "tendon_spacing"), 2.0, model2.p))),
        "no tendons": build_model(dataclasses.replace(paper, tendons=())),
        "custom tendons": build_model(custom),
        "angle_deg": build_model(swap(0, angle_deg=10.0)),
        "radius None -> value": build_model(swap(0, radius=2e-3)),
        "radius value": build_model(swap(1, radius=1e-3)),
        "kind": build_model(swap(0, kind="rod")),
        "path": build_model(swap(0, path="arc")),
        "start_section": build_model(swap(0, start_section=2)),
        "end_section": build_model(swap(1, end_section=2)),
        "tendon order": build_model(dataclasses.replace(custom, tendons=t[1:] + t[:1])),
        "one tendon fewer": build_model(dataclasses.replace(custom, tendons=t[:-1])),
        "one tendon more": build_model(dataclasses.replace(custom, tendons=t + (
            TendonParams(angle_deg=300.0, end_section=1),))),
        # Changes the key, not an expression (test below): the robot's name.
        "name": build_model(dataclasses.replace(paper, name="renamed")),
    }
    assert variants["paper rods kept at another tendon_spacing"].robot.has_paper_rods is False
    # numpy's integers are the same structure (validation accepts them, and keeps them)
    as_numpy = RobotParams(sections=tuple(dataclasses.replace(
        s, n_disks=np.int64(s.n_disks), backbone_count=np.int32(s.backbone_count))
        for s in paper.sections), name=paper.name)
    assert build_model(as_numpy, n_quad=np.int64(6)).fingerprint == model2.fingerprint
    prints = {name: m.fingerprint for name, m in variants.items()}
    prints["paper"] = model2.fingerprint
    assert len(set(prints.values())) == len(prints), prints
    # Not built to be keyed: the whole point.
    assert all(m.functions.built_groups() == [] for m in variants.values())


def test_fields_that_key_but_do_not_shape_the_expressions():
    """Fields that change the fingerprint and not an expression (one recompile at most):
    the robot's ``name``; ``subdivisions`` as such (``k`` on a robot and ``1`` on its
    :meth:`subdivided` ``(k)`` build the same expressions).  Everything else the
    fingerprint keys (the previous test) shapes the expressions."""
    import dataclasses

    one = RobotParams.uniform(1, SectionParams(n_disks=2))
    named, renamed = build_model(one), build_model(dataclasses.replace(one, name="renamed"))
    assert renamed.fingerprint != named.fingerprint
    assert _serialised(renamed) == _serialised(named)
    a, b = build_model(one, subdivisions=2), build_model(one.subdivided(2))
    assert a.robot == b.robot and a.fingerprint != b.fingerprint
    assert _serialised(a) == _serialised(b)


def test_fingerprint_follows_the_package_sources_and_casadi(monkeypatch):
    import casadi as ca

    from contirobot_casadi import codegen

    robot = RobotParams.uniform(1)
    base = build_model(robot).fingerprint
    assert build_model(robot).fingerprint == base
    with monkeypatch.context() as m:
        m.setattr(codegen, "package_source_digest", lambda: "an edited package")
        assert build_model(robot).fingerprint != base
    with monkeypatch.context() as m:
        m.setattr(ca, "__version__", "0.0.0")
        assert build_model(robot).fingerprint != base
    assert build_model(robot).fingerprint == base


def test_fingerprint_builds_no_function():
    """Keying an eight-section model (its dynamics alone take about a minute) builds none
    of its functions and takes no time."""
    import time

    start = time.perf_counter()
    model = build_model(RobotParams.uniform(8))
    fp = model.fingerprint
    elapsed = time.perf_counter() - start
    assert model.functions.built_groups() == []
    assert len(fp) == 64 and elapsed < 1.0, elapsed
