"""Robot description files: the shipped robots, round trips, and what a bad file says."""

import math
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from tolerances import EXACT, POLYLINE_ARC

from contirobot_casadi import RobotParams, SectionParams
from contirobot_casadi.parameters import BackboneParams, TendonParams
from contirobot_casadi.robot_files import (SCHEMA, _fmt, dumps, load_robot, loads, read_robot,
                                           shipped_robot_path, shipped_robots, write_robot)

if sys.version_info >= (3, 11):
    import tomllib
else:
    import tomli as tomllib

DOCS = Path(__file__).resolve().parents[1] / "docs" / "ROBOT_FILES.md"


# ----------------------------------------------------------------------------- shipped robots

def test_shipped_robots_are_found_by_name_from_anywhere(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the lookup must not depend on the working directory
    assert set(shipped_robots()) == {"paper", "single_backbone", "rao2021"}
    for name in shipped_robots():
        assert load_robot(name) == read_robot(shipped_robot_path(name))
        assert load_robot(name).name == name


def test_paper_file_is_the_paper_robot():
    robot = RobotParams.from_toml(shipped_robot_path("paper"))
    assert robot == RobotParams.paper()
    assert np.array_equal(robot.to_vector(), RobotParams.paper().to_vector())
    assert robot.paper_layout_mismatch() is None


def test_paper_rods_have_the_models_tendon_lengths(model2, rng):
    """The file's rod angles, read with the documented convention, give the model's L_ij.

    Independent of the code: each rod is the curve at distance r and angle alpha
    from the backbone in the non-twisting disk frame (Rz(Phi) Ry(theta s/L) Rz(-Phi)
    per section, Phi = phi_1 + ... + phi_i, x axis = the base frame's x at the base),
    measured as a fine polyline over its own section.
    """
    robot = load_robot("paper")

    def rz(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def ry(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])

    sig = np.linspace(0.0, 1.0, 4001)
    for _ in range(3):
        q = rng.uniform([0.1, -3.0] * 2, [1.5, 3.0] * 2)
        expected = model2.tendon_lengths(q)
        frame, origin, big_phi, lengths = np.eye(3), np.zeros(3), 0.0, []
        for i, sec in enumerate(robot.sections):
            theta, big_phi = q[2 * i], big_phi + q[2 * i + 1]
            rots = [frame @ rz(big_phi) @ ry(theta * u) @ rz(-big_phi) for u in sig]
            # Arc in the bending plane: position of arc fraction u in the section's start frame.
            arc = [sec.length / theta * np.array([(1 - math.cos(theta * u)) * math.cos(big_phi),
                                                  (1 - math.cos(theta * u)) * math.sin(big_phi),
                                                  math.sin(theta * u)]) for u in sig]
            for t in robot.tendons:
                if t.end_section != i + 1:
                    continue
                hole = t.radius_in(sec) * np.array([math.cos(t.angle), math.sin(t.angle), 0.0])
                pts = np.array([origin + frame @ a + r @ hole for a, r in zip(arc, rots)])
                lengths.append(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
            frame, origin = rots[-1], origin + frame @ arc[-1]
        np.testing.assert_allclose(lengths, expected, rtol=POLYLINE_ARC, atol=0.0)


def test_rao2021_is_the_benchmark_robot():
    """Parameters as the benchmark states them (its code: I = pi/4 r^4, radius 0.7 mm)."""
    r = load_robot("rao2021")
    assert r.n_sections == 2 and r.gravity == (0.0, 0.0, 0.0)
    for s in r.sections:
        assert s.length == 0.2 and s.n_disks == 10 and s.pitch_radius == 0.01
        assert s.backbone_count == 1 and s.youngs_modulus == 54e9
        assert math.isclose(s.backbone_second_moment, math.pi / 4 * 0.7e-3 ** 4, rel_tol=EXACT)
        assert math.isclose(s.backbone_area, math.pi * 0.7e-3 ** 2, rel_tol=EXACT)
    assert [t.angle_deg % 360 for t in r.tendons] == [90.0, 330.0, 210.0] * 2
    assert [t.end_section for t in r.tendons] == [1, 1, 1, 2, 2, 2]
    assert all(t.start_section == 1 and t.kind == "tendon" and t.path == "straight"
               and t.radius is None for t in r.tendons)
    assert "backbone" in r.paper_layout_mismatch()


def test_single_backbone_example():
    r = load_robot("single_backbone")
    assert [s.backbone_count for s in r.sections] == [1, 1] and r.n_tendons == 6
    assert r.gravity == (0.0, 0.0, -9.81)
    # Defaults left out of the file: every tendon pulls, runs straight, from the base.
    assert {(t.kind, t.path, t.start_section) for t in r.tendons} == {("tendon", "straight", 1)}


# ----------------------------------------------------------------------------- round trips

@pytest.mark.parametrize("x", [0.0, -0.0, 1.0, 0.1, 1 / 3, 2 * math.pi / 3, 9.81, -9.81, 6450.0,
                               54e9, 60e9, 1.23456789e10, 1e16, 1e300, 5e-324, 2.2250738585072014e-308,
                               6.362e-15, 2.8274333882308133e-07, 123456.0, 999999.0, 1e6])
def test_float_format_reads_back_exactly(x):
    text = _fmt(x)
    assert tomllib.loads(f"x = {text}")["x"] == x  # an independent TOML parser
    assert math.copysign(1.0, tomllib.loads(f"x = {text}")["x"]) == math.copysign(1.0, x)


def test_float_format_random(rng):
    for x in rng.standard_normal(300) * 10.0 ** rng.integers(-20, 20, 300):
        assert tomllib.loads(f"x = {_fmt(x)}")["x"] == x


def _random_robot(rng, k):
    n = int(rng.integers(1, 5))
    secs = []
    for _ in range(n):
        length = float(rng.uniform(0.02, 0.3))
        if rng.random() < 0.5:
            backbone = BackboneParams.round(float(rng.uniform(2e-4, 2e-3)), count=int(rng.integers(1, 6)),
                                            youngs_modulus=float(rng.uniform(1e9, 2e11)),
                                            density=float(rng.uniform(1e3, 9e3)),
                                            inner_diameter=float(rng.choice([0.0, 1e-4])))
        else:
            backbone = BackboneParams(count=int(rng.integers(1, 6)), area=float(rng.uniform(1e-8, 1e-6)),
                                      second_moment=float(rng.uniform(1e-16, 1e-13)),
                                      youngs_modulus=float(rng.choice([0.0, 5e10])), density=7800.0)
        secs.append(SectionParams.with_backbone(
            backbone, length=length, n_disks=int(rng.integers(1, 12)),
            disk_mass=float(rng.uniform(0, 1e-2)), disk_inertia=float(rng.uniform(0, 1e-7)),
            pitch_radius=float(rng.uniform(1e-3, 0.9 * length)),
            damping_bend=float(rng.choice([0.0, rng.uniform(0, 1e-3)])),
            damping_plane=float(rng.choice([0.0, rng.uniform(0, 1e-3)]))))
    tendons = []
    for _ in range(int(rng.integers(0, 8))):
        end = int(rng.integers(1, n + 1))
        start = int(rng.integers(1, end + 1))
        min_len = min(s.length for s in secs[start - 1:end])
        tendons.append(TendonParams(angle_deg=float(rng.uniform(-400, 400)), end_section=end,
                                    start_section=start,
                                    radius=None if rng.random() < 0.5 else float(rng.uniform(1e-3, 0.9 * min_len)),
                                    kind=str(rng.choice(["tendon", "rod"])),
                                    path=str(rng.choice(["straight", "arc"]))))
    names = ["", "my_tdcr", 'say "hi" \\ back', "Bürgner robot ø 1.4 mm", "x"]
    return RobotParams(sections=tuple(secs), gravity=tuple(rng.standard_normal(3) * 9.81),
                       tendons=tuple(tendons), name=names[k % len(names)])


def test_round_trip_random_robots(rng, tmp_path):
    for k in range(40):
        robot = _random_robot(rng, k)
        text = dumps(robot)
        assert loads(text) == robot, text
        assert dumps(loads(text)) == text  # writing is stable
    path = tmp_path / "sub" / "robot.toml"
    robot.to_toml(path)
    assert RobotParams.from_toml(path) == robot
    assert not [p for p in path.parent.iterdir() if p != path]  # no temporary file left behind


def test_round_trip_python_defaults():
    for robot in (RobotParams(), RobotParams.paper(), RobotParams.uniform(3),
                  RobotParams(tendons=()), RobotParams(sections=(SectionParams(n_disks=0),))):
        assert loads(dumps(robot)) == robot


def test_writer_refuses_what_the_file_cannot_hold():
    odd = RobotParams(sections=(SectionParams(tendon_spacing=1.0),))
    with pytest.raises(ValueError, match="tendon_spacing"):
        dumps(odd)
    with pytest.raises(ValueError, match="RobotParams"):
        dumps("paper")


def test_name_defaults_to_the_file_name(tmp_path):
    text = dumps(RobotParams.paper()).replace('name = "paper"\n', "")
    path = tmp_path / "lab_robot.toml"
    path.write_text(text)
    assert read_robot(path).name == "lab_robot"


def test_a_tube_and_explicit_cross_sections(tmp_path):
    base = dumps(load_robot("rao2021"))
    tube = loads(base.replace("diameter = 0.0014,", "diameter = 0.0014, inner_diameter = 0.001,", 1))
    s = tube.sections[0]
    assert math.isclose(s.backbone_area, math.pi / 4 * (1.4e-3 ** 2 - 1e-3 ** 2), rel_tol=EXACT)
    assert math.isclose(s.backbone_second_moment, math.pi / 64 * (1.4e-3 ** 4 - 1e-3 ** 4),
                        rel_tol=EXACT)
    explicit = loads(base.replace("diameter = 0.0014,", "area = 1e-6, second_moment = 2e-13,", 1))
    assert explicit.sections[0].backbone_area == 1e-6
    assert explicit.sections[0].backbone_second_moment == 2e-13


# ----------------------------------------------------------------------------- bad files

GOOD = """\
name = "test"
gravity = [0.0, 0.0, -9.81]

[[sections]]
length = 0.2
n_disks = 10
pitch_radius = 0.01
backbone = { count = 1, diameter = 1.4e-3, youngs_modulus = 54e9, density = 6450.0 }

[[sections]]
length = 0.2
n_disks = 10
pitch_radius = 0.01
backbone = { count = 1, diameter = 1.4e-3, youngs_modulus = 54e9, density = 6450.0 }

[[tendons]]
angle_deg = 90.0
end_section = 1

[[tendons]]
angle_deg = 90.0
end_section = 2
"""


def _nth(text, old, new, n):
    """``text`` with the n-th (1-based) occurrence of ``old`` replaced by ``new``."""
    parts = text.split(old)
    assert len(parts) > n, old
    return old.join(parts[:n]) + new + old.join(parts[n:])


def _line_of(text, fragment, n=1):
    hits = [k + 1 for k, line in enumerate(text.splitlines()) if fragment in line]
    return hits[n - 1]


# (edit: (old, new, occurrence), expected message pieces, fragment whose line is named or None)
BAD = {
    "wrong type": (("length = 0.2", 'length = "0.2"', 2),
                   [r"\[\[sections\]\] #2: length: expected a number", r'got "0\.2"'], 'length = "0.2"'),
    "bool is not a number": (("n_disks = 10", "n_disks = 10\ndisk_mass = true", 1),
                             [r"\[\[sections\]\] #1: disk_mass: expected a number", "got true"],
                             "disk_mass"),
    "unknown key": (("length = 0.2", "lenght = 0.2", 1),
                    [r"\[\[sections\]\] #1: lenght: unknown key \(did you mean \"length\"\?\)"],
                    "lenght"),
    "unknown top-level table": (("[[tendons]]", "[[tendon]]", 2),
                                [r'tendon: unknown key \(did you mean "tendons"\?\)'], "[[tendon]]"),
    "unknown backbone key": (("count = 1,", "count = 1, poisson = 0.3,", 1),
                             [r"\[\[sections\]\] #1: backbone\.poisson: unknown key"], "poisson"),
    "missing required key": (("n_disks = 10\n", "", 2),
                             [r'\[\[sections\]\] #2: missing required key "n_disks"',
                              r"number of disks"], None),
    "missing gravity": (("gravity = [0.0, 0.0, -9.81]\n", "", 1),
                        [r'missing required key "gravity"', r"m/s\^2"], None),
    "missing backbone count": (("count = 1, ", "", 2),
                               [r'\[\[sections\]\] #2: missing required key "backbone.count"'], None),
    "negative length": (("length = 0.2", "length = -0.2", 1),
                        [r"\[\[sections\]\] #1: length: expected a number > 0", r"\[m\]",
                         r"got -0\.2"], "length = -0.2"),
    "non-integer n_disks": (("n_disks = 10", "n_disks = 2.5", 1),
                            [r"n_disks: expected an integer >= 0", "got 2.5"], "n_disks = 2.5"),
    "pitch radius beyond length": (("pitch_radius = 0.01", "pitch_radius = 10", 2),
                                   [r"\[\[sections\]\] #2: pitch_radius: expected less than the "
                                    r"section's length \(0\.2 m\), got 10"], "pitch_radius = 10"),
    "end_section out of range": (("end_section = 2", "end_section = 3", 1),
                                 [r"\[\[tendons\]\] #2: end_section: expected a section number "
                                  r"1\.\.2 \(the robot has 2 section\(s\)\), got 3"],
                                 "end_section = 3"),
    "end_section zero": (("end_section = 1", "end_section = 0", 1),
                         [r"\[\[tendons\]\] #1: end_section: expected an integer >= 1"], None),
    "start after end": (("end_section = 1", "end_section = 1\nstart_section = 2", 1),
                        [r"\[\[tendons\]\] #1: start_section: expected <= end_section \(1\), got 2"],
                        "start_section = 2"),
    "unknown kind": (("end_section = 2", 'end_section = 2\nkind = "cable"', 1),
                     [r'\[\[tendons\]\] #2: kind: expected "tendon" or "rod"', r'got "cable"'],
                     "kind"),
    "unknown path": (("end_section = 2", 'end_section = 2\npath = "helix"', 1),
                     [r'\[\[tendons\]\] #2: path: expected "straight" or "arc"', r'got "helix"'],
                     "path"),
    "tendon radius beyond a section": (("end_section = 2", "end_section = 2\nradius = 0.5", 1),
                                       [r"\[\[tendons\]\] #2: radius: expected less than the length "
                                        r"of section 1"], "radius = 0.5"),
    "gravity of two components": (("[0.0, 0.0, -9.81]", "[0.0, -9.81]", 1),
                                  [r"gravity: expected 3 finite numbers", r"got \[0\.0, -9\.81\]"],
                                  "gravity"),
    "single [sections] table": (None, [r"sections: expected \[\[sections\]\] tables"],
                                "[sections]"),
    "tube inner diameter too large": (("diameter = 1.4e-3,", "diameter = 1.4e-3, inner_diameter = 2e-3,", 2),
                                      [r"\[\[sections\]\] #2: backbone\.inner_diameter: expected less "
                                       r"than the diameter \(0\.0014 m\), got 0\.002"], "inner_diameter"),
    "two cross-sections": (("diameter = 1.4e-3,", "diameter = 1.4e-3, area = 1e-6,", 1),
                           [r"\[\[sections\]\] #1: backbone: expected either diameter"], None),
    "straight tendon without disks": (("n_disks = 10", "n_disks = 0", 1),
                                      [r"\[\[tendons\]\] #1: end_section: expected a section with "
                                       r"disks"], None),
    "TOML syntax error": (("end_section = 1", "end_section = = 1", 1),
                          [r"invalid TOML"], None),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_files_say_file_table_key_and_expectation(case, tmp_path):
    edit, pieces, fragment = BAD[case]
    if edit is None:
        text = GOOD.replace("[[sections]]", "[sections]", 1).split("[[sections]]")[0]
    else:
        text = _nth(GOOD, *edit)
    path = tmp_path / "bad_robot.toml"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        read_robot(path)
    msg = str(info.value)
    assert "\n" not in msg, msg  # one line
    assert msg.startswith(str(path)), msg
    for piece in pieces:
        assert re.search(piece, msg), (piece, msg)
    if fragment is not None:  # the message names the line that is wrong
        assert msg.startswith(f"{path}:{_line_of(text, fragment)}: "), msg


def test_toml_syntax_error_names_line_and_column(tmp_path):
    text = _nth(GOOD, "end_section = 1", "end_section = = 1", 1)
    path = tmp_path / "r.toml"
    path.write_text(text)
    with pytest.raises(ValueError) as info:
        read_robot(path)
    line = _line_of(text, "= = 1")
    assert re.match(rf"^{re.escape(str(path))}:{line}:\d+: invalid TOML: \S", str(info.value))


def test_missing_key_names_the_table_header_line(tmp_path):
    text = _nth(GOOD, "n_disks = 10\n", "", 2)
    path = tmp_path / "r.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}:{_line_of(text, '[[sections]]', 2)}: "):
        read_robot(path)


def test_good_base_file_is_good():
    r = loads(GOOD)
    assert r.n_sections == 2 and r.n_tendons == 2
    # File defaults: massless disks, no damping, tendons pull and run straight from the base.
    assert r.sections[0].disk_mass == 0.0 and r.sections[0].disk_inertia == 0.0
    assert r.sections[0].damping_bend == 0.0 and r.sections[0].damping_plane == 0.0
    assert r.tendons[1] == TendonParams(angle_deg=90.0, end_section=2, start_section=1,
                                        radius=None, kind="tendon", path="straight")
    assert loads(GOOD.replace('end_section = 2', 'end_section = 2\nkind = "rod"')).tendons[1].path == "arc"
    no_tendons = GOOD.split("[[tendons]]")[0]
    assert loads(no_tendons).tendons == ()  # a file without [[tendons]] has none


def test_backbone_as_a_subtable(tmp_path):
    """``[sections.backbone]`` is the same table as the inline one, and errors find its lines."""
    inline = "backbone = { count = 1, diameter = 1.4e-3, youngs_modulus = 54e9, density = 6450.0 }\n"
    block = ("\n[sections.backbone]\ncount = 1\ndiameter = 1.4e-3\nyoungs_modulus = 54e9\n"
             "density = 6450.0\n")
    text = GOOD.replace(inline, block)
    assert loads(text) == loads(GOOD)
    bad = _nth(text, "density = 6450.0", "density = -1.0", 2)
    path = tmp_path / "r.toml"
    path.write_text(bad)
    with pytest.raises(ValueError, match=rf"^{re.escape(str(path))}:{_line_of(bad, 'density = -1.0')}: "
                                         r"\[\[sections\]\] #2: backbone\.density: expected a number > 0"):
        read_robot(path)


def test_other_read_failures(tmp_path):
    with pytest.raises(ValueError, match=r"no such robot file"):
        read_robot(tmp_path / "nothing.toml")
    bad = tmp_path / "latin1.toml"
    bad.write_bytes('name = "Bürgner"\n'.encode("latin-1"))
    with pytest.raises(ValueError, match=r"latin1\.toml: invalid TOML: not UTF-8"):
        read_robot(bad)
    with pytest.raises(ValueError, match=r"expected at least one \[\[sections\]\]"):
        loads("gravity = [0, 0, 0]\nsections = []\n")
    with pytest.raises(ValueError, match=r"<string>: .*name must be a one-line string"):
        loads(GOOD.replace('name = "test"', r'name = "two\nlines"'))


# ----------------------------------------------------------------------------- load_robot

def test_load_robot_paths_and_names(tmp_path, monkeypatch):
    path = tmp_path / "mine.toml"
    write_robot(load_robot("rao2021"), path)
    assert load_robot(path) == load_robot(str(path)) == load_robot("rao2021")
    monkeypatch.chdir(tmp_path)
    assert load_robot("mine.toml").name == "rao2021"
    assert load_robot("./mine.toml") == load_robot(path)
    with pytest.raises(ValueError, match=r"unknown robot 'pape'.*paper, rao2021, single_backbone"):
        load_robot("pape")
    with pytest.raises(ValueError, match=r"paper\.toml: no such robot file \(the shipped robot is "
                                         r"'paper', without \.toml\)"):
        load_robot("paper.toml")
    with pytest.raises(ValueError, match=r"no such robot file"):
        load_robot("elsewhere/paper.toml")
    with pytest.raises(ValueError, match="shipped robot's name or a file path"):
        load_robot(3)


# ----------------------------------------------------------------------------- documentation

def test_documentation_names_every_key_and_shipped_robot():
    doc = DOCS.read_text()
    for table, keys in SCHEMA.items():
        for key in keys:
            assert f"`{key.name}`" in doc, (table, key.name)
    for name in shipped_robots():
        assert f"`{name}`" in doc, name


def test_documentation_example_is_a_valid_file():
    block = re.search(r"```toml\n(.*?)```", DOCS.read_text(), re.S).group(1)
    r = loads(block, source="ROBOT_FILES.md")
    assert r.name == "my_tdcr" and r.n_sections == 1 and r.n_tendons == 1
    assert r.tendons[0] == TendonParams(angle_deg=90.0, end_section=1)
