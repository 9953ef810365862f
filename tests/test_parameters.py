import dataclasses
import math

import numpy as np
import pytest
from tolerances import EXACT

from contirobot_casadi import RobotParams, SectionParams, build_model
from contirobot_casadi.parameters import (BackboneParams, TendonParams, n_params, paper_rods,
                                          param_names)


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


def test_runtime_vector_of_the_paper_robot_is_unchanged():
    """p (what compiled libraries read) keeps today's entries, by name, to the bit."""
    r = RobotParams.paper()
    p, names = r.to_vector(), r.param_names()
    expected = {"length": 0.05, "backbone_area": math.pi * 0.6e-3 ** 2 / 4.0,
                "backbone_second_moment": math.pi * 0.6e-3 ** 4 / 64.0, "density": 6450.0,
                "youngs_modulus": 60e9, "pitch_radius": 3e-3, "tendon_spacing": 2.0 * math.pi / 3.0,
                "disk_mass": 2e-3, "disk_inertia": 5e-8, "damping_bend": 0.0, "damping_plane": 0.0}
    for i in range(2):
        for name, value in expected.items():
            assert p[names.index(f"sections[{i}].{name}")] == value, name
    assert list(p[-3:]) == [9.81, 0.0, 0.0] and names[-3:] == ["gravity[0]", "gravity[1]", "gravity[2]"]
    assert r == dataclasses.replace(RobotParams(), name="paper")


def test_backbone_count_sets_mass_and_stiffness():
    one = SectionParams(backbone_count=1)
    four = SectionParams()
    assert four.backbone_count == 4
    # Closed forms: E I / L per backbone, rho A L per backbone plus the disks.
    assert math.isclose(one.bending_stiffness, 60e9 * math.pi * 0.6e-3 ** 4 / 64 / 0.05, rel_tol=EXACT)
    assert math.isclose(four.bending_stiffness, 4 * one.bending_stiffness, rel_tol=EXACT)
    assert math.isclose(one.mass, 6450 * math.pi * 0.6e-3 ** 2 / 4 * 0.05 + 5 * 2e-3, rel_tol=EXACT)
    b = one.backbone
    assert (b.count, b.area, b.second_moment, b.youngs_modulus, b.density) == \
        (1, one.backbone_area, one.backbone_second_moment, one.youngs_modulus, one.density)
    assert SectionParams.with_backbone(b) == one
    assert math.isclose(b.mass_per_length, 6450 * math.pi * 0.6e-3 ** 2 / 4, rel_tol=EXACT)
    assert math.isclose(b.flexural_rigidity, 60e9 * math.pi * 0.6e-3 ** 4 / 64, rel_tol=EXACT)
    with pytest.raises(ValueError, match="backbone_count must be an integer >= 1"):
        SectionParams(backbone_count=0)
    with pytest.raises(ValueError, match="backbone must be a BackboneParams"):
        SectionParams.with_backbone("steel")


def test_backbone_params():
    solid = BackboneParams.round(1.4e-3, count=1, youngs_modulus=54e9, density=6450.0)
    assert math.isclose(solid.second_moment, math.pi / 4 * 0.7e-3 ** 4, rel_tol=EXACT)  # pi r^4 / 4
    tube = BackboneParams.round(2e-3, inner_diameter=1e-3, count=2, youngs_modulus=54e9,
                                density=6450.0)
    assert math.isclose(tube.area, math.pi * (1e-3 ** 2 - 0.5e-3 ** 2), rel_tol=EXACT)
    assert math.isclose(tube.second_moment, math.pi / 4 * (1e-3 ** 4 - 0.5e-3 ** 4), rel_tol=EXACT)
    # The default section is a 0.6 mm solid rod, bit for bit.
    d = SectionParams.with_round_backbone(0.6e-3)
    assert (d.backbone_area, d.backbone_second_moment) == \
        (SectionParams().backbone_area, SectionParams().backbone_second_moment)
    for kw, msg in [({"count": 0}, "count must be an integer >= 1"),
                    ({"count": 1.0}, "count must be an integer"),
                    ({"area": 0.0}, "area must be > 0"),
                    ({"youngs_modulus": -1.0}, "youngs_modulus must be >= 0"),
                    ({"density": float("nan")}, "density must be finite")]:
        with pytest.raises(ValueError, match=msg):
            dataclasses.replace(solid, **kw)
    with pytest.raises(ValueError, match="inner_diameter"):
        BackboneParams.round(1e-3, inner_diameter=1e-3, count=1, youngs_modulus=1.0, density=1.0)


def test_tendon_params_defaults_and_validation():
    t = TendonParams(angle_deg=90, end_section=2)
    assert (t.start_section, t.radius, t.kind, t.path) == (1, None, "tendon", "straight")
    assert t.angle == math.pi / 2 and list(t.section_indices) == [0, 1]
    assert TendonParams(angle_deg=0.0, end_section=1, kind="rod").path == "arc"
    assert TendonParams(angle_deg=0.0, end_section=1, kind="rod", path="straight").path == "straight"
    sec = SectionParams()
    assert t.radius_in(sec) == sec.pitch_radius
    assert TendonParams(angle_deg=0.0, end_section=1, radius=1e-3).radius_in(sec) == 1e-3
    for kw, msg in [({"angle_deg": float("inf")}, "angle_deg must be finite"),
                    ({"angle_deg": "north"}, "angle_deg must be a real number"),
                    ({"end_section": 0}, "end_section must be an integer >= 1"),
                    ({"end_section": True}, "end_section must be an integer"),
                    ({"start_section": 3}, r"start_section \(3\) must be <= end_section \(2\)"),
                    ({"radius": 0.0}, "radius must be > 0"),
                    ({"kind": "cable"}, "kind must be one of"),
                    ({"path": "helix"}, "path must be one of")]:
        with pytest.raises(ValueError, match=msg):
            dataclasses.replace(t, **kw)


def test_robot_tendons():
    r = RobotParams.paper()
    # Default: three arc rods per section, only in their own section, at the pitch radius.
    assert r.n_tendons == 6 and r.tendons == paper_rods(r.sections)
    assert [t.angle_deg for t in r.tendons] == [0.0, 240.0, 120.0] * 2
    assert [(t.start_section, t.end_section) for t in r.tendons] == [(1, 1)] * 3 + [(2, 2)] * 3
    assert {(t.kind, t.path, t.radius) for t in r.tendons} == {("rod", "arc", None)}
    assert RobotParams(tendons=()).n_tendons == 0
    assert RobotParams.uniform(3).n_tendons == 9
    # with_vector keeps the structure: tendons, backbone counts, name.
    mine = RobotParams(sections=(SectionParams(backbone_count=1),), name="mine",
                       tendons=(TendonParams(angle_deg=10.0, end_section=1),))
    assert mine.with_vector(mine.to_vector()) == mine
    assert mine.paper_layout_mismatch() == \
        "section 1 has 1 backbone(s); the paper's model has 4 per section"
    assert "not the paper's three arc rods" in RobotParams(tendons=()).paper_layout_mismatch()
    assert RobotParams.uniform(3).paper_layout_mismatch() is None
    one = TendonParams(angle_deg=0.0, end_section=1)
    for kw, msg in [({"tendons": (one, "rope")}, r"tendons\[1\] must be a TendonParams"),
                    ({"tendons": one}, "must be a tuple of TendonParams"),
                    ({"tendons": (TendonParams(angle_deg=0.0, end_section=3),)},
                     r"tendons\[0\].end_section is 3, but the robot has 2 section\(s\)"),
                    ({"tendons": (TendonParams(angle_deg=0.0, end_section=2, radius=0.05),)},
                     r"radius \(0.05 m\) must be smaller than the length of section 1"),
                    ({"sections": (SectionParams(), SectionParams(n_disks=0)),
                      "tendons": (TendonParams(angle_deg=0.0, end_section=2),)},
                     "ends at the last disk of section 2, which has n_disks = 0"),
                    ({"name": "two\nlines"}, "name must be a one-line string"),
                    ({"name": 7}, "name must be a one-line string")]:
        with pytest.raises(ValueError, match=msg):
            dataclasses.replace(r, **kw)
    # An arc rod needs no disk to end on (the paper robot without disks stays valid).
    RobotParams(sections=(SectionParams(n_disks=0),))


def test_subdivided_robot_keeps_disks_and_tendons_in_place():
    secs = (SectionParams(length=0.1, n_disks=4, damping_bend=0.2, damping_plane=0.1),
            SectionParams(length=0.06, n_disks=0, backbone_count=2))
    tendons = (TendonParams(angle_deg=10.0, end_section=1),
               TendonParams(angle_deg=20.0, start_section=2, end_section=2, kind="rod"),
               TendonParams(angle_deg=30.0, end_section=2, path="arc", radius=4e-3))
    r = RobotParams(sections=secs, tendons=tendons, name="split")
    assert r.subdivided(1) is r
    s = r.subdivided(2)
    assert s.n_sections == 4 and s.name == "split" and s.disks == (2, 2, 0, 0)
    assert [x.length for x in s.sections] == [0.05, 0.05, 0.03, 0.03]
    assert s.backbone_counts == (4, 4, 2, 2)
    assert [x.disk_mass for x in s.sections] == [secs[0].disk_mass] * 2 + [secs[1].disk_mass] * 2
    assert [(x.damping_bend, x.damping_plane) for x in s.sections[:2]] == [(0.4, 0.2)] * 2
    assert [(t.start_section, t.end_section) for t in s.tendons] == [(1, 2), (3, 4), (1, 4)]
    assert [(t.angle_deg, t.radius, t.kind, t.path) for t in s.tendons] == \
        [(t.angle_deg, t.radius, t.kind, t.path) for t in tendons]
    # Total mass is unchanged (disks stay, backbones are split).
    assert math.isclose(sum(x.mass for x in s.sections), sum(x.mass for x in secs),
                        rel_tol=EXACT)
    # The paper's rods become rods over both halves of their section.
    paper = RobotParams.paper().subdivided(5)
    assert paper.n_sections == 10 and paper.disks == (1,) * 10 and not paper.has_paper_rods
    assert [(t.start_section, t.end_section) for t in paper.tendons] == \
        [(1, 5)] * 3 + [(6, 10)] * 3
    for k, msg in [(3, "subdivisions = 3 does not divide n_disks = 4 of section 1"),
                   (0, "subdivisions must be an integer >= 1"),
                   (2.0, "subdivisions must be an integer >= 1"),
                   (True, "subdivisions must be an integer >= 1")]:
        with pytest.raises(ValueError, match=msg):
            r.subdivided(k)
    with pytest.raises(ValueError, match="not longer than its hole radius 0.004 m"):
        RobotParams(sections=(SectionParams(length=0.02, n_disks=5),), tendons=tendons[:1]
                    + (TendonParams(angle_deg=0.0, end_section=1, radius=4e-3),)).subdivided(5)


def test_symbolic_params_carry_the_backbone_counts():
    import casadi as ca

    from contirobot_casadi.parameters import SymbolicParams

    p = ca.DM(RobotParams.paper().to_vector())
    assert SymbolicParams(p, 2).section(1).backbone_count == 4
    assert SymbolicParams(p, 2, (1, 3)).section(1).backbone_count == 3
    with pytest.raises(ValueError, match="backbone_counts must have 2 entries"):
        SymbolicParams(p, 2, (1,))
    with pytest.raises(ValueError, match=r"backbone_counts\[0\] must be an integer >= 1"):
        SymbolicParams(p, 2, (0, 1))
    assert RobotParams.paper().has_paper_rods and not RobotParams(tendons=()).has_paper_rods
