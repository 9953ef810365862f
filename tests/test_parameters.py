import dataclasses
import math

import numpy as np
import pytest

from contirobot_casadi import RobotParams, SectionParams, build_model
from contirobot_casadi.parameters import n_params, param_names


def test_paper_robot_matches_spec_table():
    r = RobotParams.paper()
    assert r.n_sections == 2 and r.gravity == (9.81, 0.0, 0.0)
    s = r.sections[0]
    assert s.length == 0.05 and s.n_disks == 5 and s.disk_mass == 2e-3 and s.disk_inertia == 5e-8
    assert s.pitch_radius == 3e-3 and math.isclose(s.tendon_spacing, 2 * math.pi / 3)
    assert math.isclose(s.backbone_area, 2.827e-7, rel_tol=1e-3)
    assert math.isclose(s.backbone_second_moment, 6.362e-15, rel_tol=1e-3)
    assert s.youngs_modulus == 60e9 and s.density == 6450.0


def test_round_backbone_geometry():
    s = SectionParams.with_round_backbone(1e-3)
    assert math.isclose(s.backbone_area, math.pi * 1e-6 / 4)
    assert math.isclose(s.backbone_second_moment, math.pi * 1e-12 / 64)


def test_vector_roundtrip_and_names():
    r = RobotParams(sections=(SectionParams(), SectionParams(length=0.07, n_disks=2)),
                    gravity=(0.0, 0.0, -9.81))
    p = r.to_vector()
    assert p.shape == (n_params(2),) and len(param_names(2)) == p.size
    assert p[param_names(2).index("sections[1].length")] == 0.07
    assert r.with_vector(p) == r
    with pytest.raises(ValueError, match="p must have"):
        r.with_vector(p[:-1])


def test_replace_gives_valid_new_robots():
    r = RobotParams.paper()
    one = dataclasses.replace(r, sections=r.sections[:1], tendons=None)
    no_disks = dataclasses.replace(r, sections=tuple(dataclasses.replace(s, n_disks=0)
                                                     for s in r.sections))
    zero_g = dataclasses.replace(r, gravity=(0.0, 0.0, 0.0))
    for robot in (one, no_disks, zero_g):
        m = build_model(robot)
        q = np.full(m.nq, 0.3)
        assert np.all(np.isfinite(m.forward_dynamics(q, np.zeros(m.nq), np.zeros(m.nq))))
    # Without gravity G is the bending stiffness alone: k theta on theta, nothing on phi.
    g = build_model(zero_g).gravity([0.3, 1.0, 0.2, -2.0])
    k = [s.bending_stiffness for s in zero_g.sections]
    assert np.allclose(g, [k[0] * 0.3, 0.0, k[1] * 0.2, 0.0], rtol=1e-12, atol=1e-18)


@pytest.mark.parametrize("field,value,msg", [
    ("length", 0.0, "length must be > 0"),
    ("length", -1.0, "length must be > 0"),
    ("length", float("nan"), "length must be finite"),
    ("disk_mass", -1e-3, "disk_mass must be >= 0"),
    ("n_disks", -1, "n_disks must be an integer"),
    ("n_disks", 2.5, "n_disks must be an integer"),
    ("density", 0.0, "density must be > 0"),
    ("youngs_modulus", float("inf"), "youngs_modulus must be finite"),
    ("pitch_radius", 0.2, "pitch_radius"),
    ("damping_bend", -0.1, "damping_bend must be >= 0"),
    ("disk_inertia", "heavy", "disk_inertia must be a real number"),
])
def test_section_validation(field, value, msg):
    with pytest.raises(ValueError, match=msg):
        SectionParams(**{field: value})
    with pytest.raises(ValueError, match=msg):
        dataclasses.replace(SectionParams(), **{field: value})


def test_robot_validation():
    with pytest.raises(ValueError, match="empty"):
        RobotParams(sections=())
    with pytest.raises(ValueError, match="3 components"):
        RobotParams(gravity=(0.0, 9.81))
    with pytest.raises(ValueError, match=r"gravity\[1\] must be finite"):
        RobotParams(gravity=(0.0, float("nan"), 0.0))
    with pytest.raises(ValueError, match=r"sections\[1\] must be a SectionParams"):
        RobotParams(sections=(SectionParams(), "section"))
    with pytest.raises(ValueError, match="n_sections"):
        RobotParams.uniform(0)
    assert RobotParams.uniform(3).n_sections == 3
