"""Robot description files: a robot as a TOML file a user writes by hand.

The format is documented in docs/ROBOT_FILES.md (keys, units, defaults,
conventions).  Reading uses the standard library's ``tomllib`` (``tomli`` below
Python 3.11); writing uses the small writer here, because the format is flat
(top-level keys, two arrays of tables, one inline table) and a writer for it is
shorter than a dependency.

Every error in a file is one ``ValueError`` whose message names the file (and
the line where it can tell), the table (``[[sections]] #2``: tables counted
from 1, as ``end_section`` counts them), the key and what was expected.
Unknown keys are errors, so a misspelt key cannot be silently ignored.

Robots shipped with the package (``paper``, ``single_backbone``, ``rao2021``)
live in ``contirobot_casadi/robots/`` and are found by name with
:func:`load_robot`.  Everything here is a pure function of its inputs and safe
to call from several threads.
"""

from __future__ import annotations

import difflib
import math
import os
import re
import sys
from dataclasses import MISSING, dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any, Iterator

from .codegen import _atomic_write
from .parameters import (TENDON_KINDS, TENDON_PATHS, BackboneParams, RobotParams,
                         SectionParams, TendonParams, round_section)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

__all__ = ["read_robot", "write_robot", "loads", "dumps", "load_robot", "shipped_robots",
           "shipped_robot_path"]

# ----------------------------------------------------------------------------- schema


@dataclass(frozen=True)
class _Key:
    """One key of a table: its type, constraint, default and what it means (with units)."""

    name: str
    kind: str                 # number, integer, string, choice, vector3, table, tables
    doc: str                  # what the value is, with its unit: used in errors and comments
    required: bool = False
    positive: bool = False    # numbers: > 0
    nonnegative: bool = False  # numbers: >= 0; integers: the minimum is `minimum`
    minimum: int = 0
    choices: tuple[str, ...] = ()


_TOP = (
    _Key("name", "string", "a one-line name (default: the file name without .toml)"),
    _Key("gravity", "vector3", "gravitational acceleration in the base frame [m/s^2]",
         required=True),
    _Key("sections", "tables", "the sections, base to tip", required=True),
    _Key("tendons", "tables", "the tendons and rods, in input order"),
)
_SECTION = (
    _Key("length", "number", "arc length of the section [m]", required=True, positive=True),
    _Key("n_disks", "integer", "number of disks, at k*length/n_disks, k = 1..n_disks",
         required=True, minimum=0),
    _Key("disk_mass", "number", "mass of one disk [kg]", nonnegative=True),
    _Key("disk_inertia", "number", "moment of inertia of one disk about a bending axis [kg m^2]",
         nonnegative=True),
    _Key("pitch_radius", "number", "default distance of the tendon holes from the backbone [m]",
         required=True, positive=True),
    _Key("backbone", "table", "the section's backbones", required=True),
    _Key("damping_bend", "number", "viscous damping on the bending angle [N m s/rad]",
         nonnegative=True),
    _Key("damping_plane", "number", "viscous damping on the bending-plane angle [N m s/rad]",
         nonnegative=True),
)
# The polar moment of the disks comes with the rotary-inertia correction of the
# model; the key exists as soon as SectionParams has the field.
if "disk_polar_inertia" in SectionParams.__dataclass_fields__:
    _SECTION += (_Key("disk_polar_inertia", "number",
                      "moment of inertia of one disk about the backbone [kg m^2] "
                      "(default: 2 * disk_inertia, a thin disk)", nonnegative=True),)
_BACKBONE = (
    _Key("count", "integer", "number of identical backbones", required=True, minimum=1),
    _Key("diameter", "number", "diameter of one backbone, a solid rod or tube [m]",
         positive=True),
    _Key("inner_diameter", "number", "inner diameter of a tube [m] (default 0: a solid rod)",
         nonnegative=True),
    _Key("area", "number", "cross-section area of one backbone [m^2] (instead of diameter)",
         positive=True),
    _Key("second_moment", "number",
         "second moment of area of one backbone [m^4] (instead of diameter)", positive=True),
    _Key("youngs_modulus", "number", "Young's modulus [Pa]", required=True, nonnegative=True),
    _Key("density", "number", "density [kg/m^3]", required=True, positive=True),
)
_TENDON = (
    _Key("angle_deg", "number", "hole angle in the disk frame, from the local x axis [deg]",
         required=True),
    _Key("radius", "number", "distance of the holes from the backbone [m] "
         "(default: the pitch radius of each section it passes)", positive=True),
    _Key("end_section", "integer", "the section, counted from 1, at whose last disk it ends",
         required=True, minimum=1),
    _Key("start_section", "integer", "the first section it runs through, counted from 1",
         minimum=1),
    _Key("kind", "choice", "a tendon pulls only, a rod also pushes", choices=TENDON_KINDS),
    _Key("path", "choice", "straight between the holes of consecutive disks, or an arc "
         "parallel to the backbone", choices=TENDON_PATHS),
)

#: Every table of the format and its keys, for the documentation test.
SCHEMA = {"top level": _TOP, "[[sections]]": _SECTION, "backbone": _BACKBONE,
          "[[tendons]]": _TENDON}

# ----------------------------------------------------------------------------- errors


def _show(value: object) -> str:
    """A TOML value as the user wrote it, for 'got ...' in messages."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, dict):
        return "a table"
    if isinstance(value, list):
        if value and all(isinstance(v, dict) for v in value):
            return f"{len(value)} table(s)"
        return "[" + ", ".join(_show(v) for v in value) + "]"
    if isinstance(value, (int, float)):
        return repr(value)
    return f"{value} (a {type(value).__name__})"


class _Where:
    """Where in a file a table is, to name it (and its line) in error messages."""

    def __init__(self, source: str, lines: list[str], table: str | None = None,
                 index: int | None = None) -> None:
        self.source, self.lines, self.table, self.index = source, lines, table, index

    def child(self, table: str, index: int) -> "_Where":
        return _Where(self.source, self.lines, table, index)

    @property
    def label(self) -> str:
        return "" if self.table is None else f"[[{self.table}]] #{self.index}: "

    def error(self, key: str | None, message: str, *, at_header: bool = False) -> ValueError:
        line = _locate(self.lines, self.table, self.index, key, at_header)
        where = f"{self.source}:{line}" if line is not None else self.source
        what = f"{key}: " if key else ""
        return ValueError(f"{where}: {self.label}{what}{message}")


_HEADER = re.compile(r"^\s*(\[\[?)\s*([A-Za-z0-9_.\-\"' ]+?)\s*\]\]?\s*(#.*)?$")


def _headers(lines: list[str]) -> Iterator[tuple[int, str, bool]]:
    """(0-based line, table name, is an array of tables) of every table header."""
    for n, text in enumerate(lines):
        m = _HEADER.match(text)
        if m:
            yield n, m.group(2).replace(" ", "").replace('"', "").replace("'", ""), \
                m.group(1) == "[["


def _locate(lines: list[str], table: str | None, index: int | None, key: str | None,
            at_header: bool) -> int | None:
    """Best-effort 1-based line of ``key`` in the ``index``-th ``[[table]]`` (None: unsure).

    A line is reported only when exactly one line matches: an ambiguous key gets
    no line rather than a wrong one.
    """
    heads = list(_headers(lines))
    if table is None:
        start, stop = 0, heads[0][0] if heads else len(lines)
        header = None
    else:
        own = [h for h in heads if h[1] == table and h[2]]
        if index is None or index > len(own):
            return None
        header = own[index - 1][0]
        start = header + 1
        later = [h[0] for h in heads if h[0] > header and not h[1].startswith(table + ".")]
        stop = later[0] if later else len(lines)
    if at_header or key is None:
        return None if header is None else header + 1
    if table is None:  # a top-level key may be a table: [[key]] or [key]
        named = [h[0] for h in heads if h[1] == key]
        if len(named) == 1:
            return named[0] + 1
    parts = key.split(".")
    pattern = r"\s*\.\s*".join(rf"[\"']?{re.escape(p)}[\"']?" for p in parts)
    candidates = [rf"^\s*{pattern}\s*="]
    if len(parts) > 1:  # an inline table on its parent's line, or a [table.sub] block
        parent, leaf = re.escape(parts[0]), re.escape(parts[-1])
        candidates.append(rf"^\s*[\"']?{parent}[\"']?\s*=.*\b{leaf}\s*=")
    for cand in candidates:
        rx = re.compile(cand)
        hits = [n for n in range(start, stop) if rx.match(lines[n])]
        if len(hits) == 1:
            return hits[0] + 1
    if len(parts) > 1 and table is not None:  # [sections.backbone] with `count = ...`
        sub = [h[0] for h in heads if start <= h[0] < stop and h[1] == f"{table}.{parts[0]}"]
        if len(sub) == 1:
            nxt = [h[0] for h in heads if h[0] > sub[0]]
            end = nxt[0] if nxt else len(lines)
            rx = re.compile(rf"^\s*[\"']?{re.escape(parts[-1])}[\"']?\s*=")
            hits = [n for n in range(sub[0] + 1, end) if rx.match(lines[n])]
            if len(hits) == 1:
                return hits[0] + 1
    return None


# ----------------------------------------------------------------------------- reading


def _check_keys(where: _Where, table: dict, schema: tuple[_Key, ...], prefix: str = "") -> None:
    names = [k.name for k in schema]
    for key in table:
        if key not in names:
            close = difflib.get_close_matches(key, names, n=1)
            hint = f' (did you mean "{close[0]}"?)' if close else ""
            raise where.error(prefix + key, f"unknown key{hint}; expected one of: "
                              f"{', '.join(names)}")
    for k in schema:
        if k.required and k.name not in table:
            raise where.error(None, f'missing required key "{prefix}{k.name}" ({k.doc})',
                              at_header=True)


def _value(where: _Where, table: dict, key: _Key, prefix: str = "") -> Any:
    """The checked value of ``key`` in ``table`` (None when absent)."""
    if key.name not in table:
        return None
    v = table[key.name]
    name = prefix + key.name
    if key.kind == "number":
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise where.error(name, f"expected a number ({key.doc}), got {_show(v)}")
        x = float(v)
        if not math.isfinite(x):
            raise where.error(name, f"expected a finite number ({key.doc}), got {_show(v)}")
        if key.positive and x <= 0.0:
            raise where.error(name, f"expected a number > 0 ({key.doc}), got {_show(v)}")
        if key.nonnegative and x < 0.0:
            raise where.error(name, f"expected a number >= 0 ({key.doc}), got {_show(v)}")
        return x
    if key.kind == "integer":
        if isinstance(v, bool) or not isinstance(v, int) or v < key.minimum:
            raise where.error(name, f"expected an integer >= {key.minimum} ({key.doc}), "
                              f"got {_show(v)}")
        return v
    if key.kind == "string":
        if not isinstance(v, str):
            raise where.error(name, f"expected a string ({key.doc}), got {_show(v)}")
        return v
    if key.kind == "choice":
        if v not in key.choices:
            opts = " or ".join(_toml_string(c) for c in key.choices)
            raise where.error(name, f"expected {opts} ({key.doc}), got {_show(v)}")
        return v
    if key.kind == "vector3":
        if not isinstance(v, list) or len(v) != 3 or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
                for x in v):
            raise where.error(name, f"expected 3 finite numbers ({key.doc}), got {_show(v)}")
        return tuple(float(x) for x in v)
    if key.kind == "table":
        if not isinstance(v, dict):
            raise where.error(name, f"expected a table, e.g. {name} = {{ count = 1, ... }} "
                              f"({key.doc}), got {_show(v)}")
        return v
    if key.kind == "tables":
        if isinstance(v, dict):
            raise where.error(name, f"expected [[{name}]] tables (one per item), got a single "
                              f"[{name}] table")
        if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
            raise where.error(name, f"expected [[{name}]] tables ({key.doc}), got {_show(v)}")
        return v
    raise AssertionError(key.kind)  # pragma: no cover - the schema has no other kinds


def _section(where: _Where, table: dict) -> SectionParams:
    _check_keys(where, table, _SECTION)
    vals = {k.name: _value(where, table, k) for k in _SECTION}
    if vals["pitch_radius"] >= vals["length"]:
        raise where.error("pitch_radius", f"expected less than the section's length "
                          f"({table['length']!r} m), got {table['pitch_radius']!r}")
    backbone = _backbone(where, vals.pop("backbone"))
    kw = {k: v for k, v in vals.items() if v is not None}
    kw.setdefault("disk_mass", 0.0)
    kw.setdefault("disk_inertia", 0.0)
    return SectionParams.with_backbone(backbone, **kw)


def _backbone(where: _Where, table: dict) -> BackboneParams:
    _check_keys(where, table, _BACKBONE, prefix="backbone.")
    v = {k.name: _value(where, table, k, prefix="backbone.") for k in _BACKBONE}
    explicit = v["area"] is not None or v["second_moment"] is not None
    if v["diameter"] is not None:
        if explicit:
            raise where.error("backbone", "expected either diameter (and inner_diameter) or "
                              "area and second_moment, got both")
        inner = 0.0 if v["inner_diameter"] is None else v["inner_diameter"]
        if inner >= v["diameter"]:
            raise where.error("backbone.inner_diameter", f"expected less than the diameter "
                              f"({table['diameter']!r} m), got {table['inner_diameter']!r}")
        area, second_moment = round_section(v["diameter"], inner)
    else:
        if v["inner_diameter"] is not None:
            raise where.error("backbone.inner_diameter", "expected only with diameter")
        if v["area"] is None or v["second_moment"] is None:
            raise where.error("backbone", "expected the cross-section: diameter (a solid rod "
                              "[m]), or area [m^2] and second_moment [m^4]")
        area, second_moment = v["area"], v["second_moment"]
    return BackboneParams(count=v["count"], area=area, second_moment=second_moment,
                          youngs_modulus=v["youngs_modulus"], density=v["density"])


def _tendon(where: _Where, table: dict, sections: tuple[SectionParams, ...]) -> TendonParams:
    _check_keys(where, table, _TENDON)
    v = {k.name: _value(where, table, k) for k in _TENDON}
    n = len(sections)
    if v["end_section"] > n:
        raise where.error("end_section", f"expected a section number 1..{n} (the robot has {n} "
                          f"section(s)), got {v['end_section']}")
    start = 1 if v["start_section"] is None else v["start_section"]
    if start > v["end_section"]:
        raise where.error("start_section", f"expected <= end_section ({v['end_section']}), "
                          f"got {start}")
    kind = v["kind"] or "tendon"
    path = v["path"] or ("arc" if kind == "rod" else "straight")
    if path == "straight" and sections[v["end_section"] - 1].n_disks == 0:
        raise where.error("end_section", f"expected a section with disks: a straight tendon "
                          f"ends at the last disk, and section {v['end_section']} has n_disks = 0")
    if v["radius"] is not None:
        for i in range(start - 1, v["end_section"]):
            if v["radius"] >= sections[i].length:
                raise where.error("radius", f"expected less than the length of section {i + 1} "
                                  f"({sections[i].length!r} m), got {table['radius']!r}")
    return TendonParams(angle_deg=v["angle_deg"], end_section=v["end_section"],
                        start_section=start, radius=v["radius"], kind=kind, path=path)


def _robot(data: dict, where: _Where, default_name: str) -> RobotParams:
    _check_keys(where, data, _TOP)
    top = {k.name: _value(where, data, k) for k in _TOP}
    if not top["sections"]:
        raise where.error("sections", "expected at least one [[sections]] table")
    sections = tuple(_section(where.child("sections", i + 1), t)
                     for i, t in enumerate(top["sections"]))
    tendons = tuple(_tendon(where.child("tendons", i + 1), t, sections)
                    for i, t in enumerate(top["tendons"] or ()))
    name = default_name if top["name"] is None else top["name"]
    try:
        return RobotParams(sections=sections, gravity=top["gravity"], tendons=tendons, name=name)
    except ValueError as e:  # what the checks above do not catch (e.g. a name with a newline)
        raise ValueError(f"{where.source}: {e}") from None


_TOML_POSITION = re.compile(r"^(.*?)\s*\(at line (\d+), column (\d+)\)$")


def loads(text: str, source: str = "<string>", name: str = "") -> RobotParams:
    """A robot from the text of a description file.

    Parameters
    ----------
    text : str
        The TOML text.
    source : str
        What to call it in error messages (a file name).
    name : str
        The robot's name if the text has no ``name`` key.

    Raises
    ------
    ValueError
        One line naming ``source``, the table, the key and what was expected.
    """
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        msg = str(e)
        m = _TOML_POSITION.match(msg)
        if m:
            raise ValueError(f"{source}:{m.group(2)}:{m.group(3)}: invalid TOML: "
                             f"{m.group(1)}") from None
        raise ValueError(f"{source}: invalid TOML: {msg}") from None
    return _robot(data, _Where(source, text.splitlines()), name)


def read_robot(path: str | os.PathLike) -> RobotParams:
    """A robot from a description file (its name defaults to the file name without .toml).

    Raises
    ------
    ValueError
        If the file cannot be read or is not a valid description (one line
        naming the file, the table, the key and what was expected).
    """
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"{p}: no such robot file") from None
    except OSError as e:
        raise ValueError(f"{p}: cannot read the robot file ({e.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"{p}: invalid TOML: not UTF-8 text (byte {e.start})") from None
    return loads(text, source=str(p), name=p.stem)


# ----------------------------------------------------------------------------- writing


def _toml_string(s: str) -> str:
    """A TOML basic string: quotes, backslashes and control characters escaped."""
    out = []
    for c in s:
        if c in '"\\':
            out.append("\\" + c)
        elif ord(c) < 32 or ord(c) == 127:
            out.append(f"\\u{ord(c):04x}")
        else:
            out.append(c)
    return '"' + "".join(out) + '"'


def _fmt(v: float) -> str:
    """The shortest TOML float that reads back as exactly ``v`` (exponent form for large values)."""
    v = float(v)
    r = repr(v)
    if "e" not in r and abs(v) >= 1e6:
        for digits in range(17):
            r = f"{v:.{digits}e}"
            if float(r) == v:
                break
    if "e" in r:  # TOML accepts 5e-8; drop Python's "+" and leading zeros of the exponent
        mantissa, exponent = r.split("e")
        r = f"{mantissa}e{int(exponent)}"
    assert float(r) == v
    return r


def _diameter(area: float, second_moment: float) -> float | None:
    """The diameter whose solid round rod has exactly this area and second moment, if any."""
    d0 = math.sqrt(4.0 * area / math.pi)
    candidates = {float(f"{d0:.{n}g}") for n in range(1, 18)}
    x_lo = x_hi = d0
    candidates.add(d0)
    for _ in range(4):  # a few ulps around, for round-off in the square root
        x_lo, x_hi = math.nextafter(x_lo, 0.0), math.nextafter(x_hi, math.inf)
        candidates.update((x_lo, x_hi))
    exact = [d for d in candidates if d > 0 and round_section(d) == (area, second_moment)]
    return min(exact, key=lambda d: (len(repr(d)), d)) if exact else None


def _writable_sections(robot: RobotParams) -> None:
    """Refuse robots the file cannot hold, rather than writing a different robot."""
    written = {"length", "n_disks", "disk_mass", "disk_inertia", "pitch_radius", "damping_bend",
               "damping_plane", "backbone_area", "backbone_second_moment", "density",
               "youngs_modulus", "backbone_count", "disk_polar_inertia"}
    default_spacing = SectionParams.__dataclass_fields__["tendon_spacing"].default
    for i, s in enumerate(robot.sections):
        if s.tendon_spacing != default_spacing:
            raise ValueError(f"RobotParams.sections[{i}].tendon_spacing = {s.tendon_spacing!r} "
                             f"cannot be written: a robot file lists its tendons instead "
                             f"(the paper rods' spacing is fixed at 120 deg)")
        for f in fields(s):
            if f.name in written or f.name == "tendon_spacing":
                continue
            default = f.default if f.default is not MISSING else None
            if getattr(s, f.name) != default:
                raise ValueError(f"RobotParams.sections[{i}].{f.name} has no key in the robot "
                                 f"file format (docs/ROBOT_FILES.md)")


def dumps(robot: RobotParams) -> str:
    """The description file of ``robot``; :func:`loads` reads it back equal.

    Raises
    ------
    ValueError
        If the robot has a field the format cannot hold (a non-default
        ``tendon_spacing``).
    """
    if not isinstance(robot, RobotParams):
        raise ValueError(f"robot must be a RobotParams, got {robot!r}")
    _writable_sections(robot)
    out = ["# Robot description file (docs/ROBOT_FILES.md): SI units, angles in degrees.",
           f"name = {_toml_string(robot.name)}",
           f"gravity = [{', '.join(_fmt(g) for g in robot.gravity)}]  # m/s^2, base frame"]
    for i, s in enumerate(robot.sections):
        out += ["", f"[[sections]]  # section {i + 1}",
                f"length = {_fmt(s.length)}  # m",
                f"n_disks = {s.n_disks}",
                f"disk_mass = {_fmt(s.disk_mass)}  # kg",
                f"disk_inertia = {_fmt(s.disk_inertia)}  # kg m^2, about a bending axis"]
        polar = getattr(s, "disk_polar_inertia", None)
        if polar is not None:
            out.append(f"disk_polar_inertia = {_fmt(polar)}  # kg m^2, about the backbone")
        out.append(f"pitch_radius = {_fmt(s.pitch_radius)}  # m")
        for key in ("damping_bend", "damping_plane"):
            if getattr(s, key) != 0.0:
                out.append(f"{key} = {_fmt(getattr(s, key))}  # N m s/rad")
        d = _diameter(s.backbone_area, s.backbone_second_moment)
        cross, unit = ((f"diameter = {_fmt(d)}", "m") if d is not None else
                       (f"area = {_fmt(s.backbone_area)}, "
                        f"second_moment = {_fmt(s.backbone_second_moment)}", "m^2, m^4"))
        out.append(f"backbone = {{ count = {s.backbone_count}, {cross}, "
                   f"youngs_modulus = {_fmt(s.youngs_modulus)}, density = {_fmt(s.density)} }}"
                   f"  # {unit}, Pa, kg/m^3")
    for k, t in enumerate(robot.tendons or ()):
        out += ["", f"[[tendons]]  # tendon {k + 1}",
                f"angle_deg = {_fmt(t.angle_deg)}  # deg, disk frame, from the local x axis"]
        if t.radius is not None:
            out.append(f"radius = {_fmt(t.radius)}  # m")
        out += [f"start_section = {t.start_section}",
                f"end_section = {t.end_section}",
                f"kind = {_toml_string(t.kind)}",
                f"path = {_toml_string(t.path or '')}"]
    return "\n".join(out) + "\n"


def write_robot(robot: RobotParams, path: str | os.PathLike) -> None:
    """Write ``robot`` to ``path`` atomically (readers see the old file or the new one)."""
    text = dumps(robot)
    _atomic_write(Path(path), text)


# ----------------------------------------------------------------------------- shipped robots


def _shipped_dir():  # noqa: ANN202 - an importlib.resources Traversable
    return resources.files(__package__).joinpath("robots")


def shipped_robots() -> tuple[str, ...]:
    """Names of the robots shipped with the package, e.g. ``("paper", "rao2021", ...)``."""
    return tuple(sorted(f.name[:-5] for f in _shipped_dir().iterdir()
                        if f.name.endswith(".toml")))


def shipped_robot_path(name: str) -> Path:
    """The file of the shipped robot ``name`` (``ValueError`` listing them if unknown)."""
    names = shipped_robots()
    if name not in names:
        raise ValueError(f"unknown robot {name!r}: the shipped robots are {', '.join(names)}")
    return Path(str(_shipped_dir().joinpath(f"{name}.toml")))


def load_robot(spec: str | os.PathLike) -> RobotParams:
    """A robot from the name of a shipped robot or the path of a description file.

    A string without a path separator and without the ``.toml`` suffix is the
    name of a shipped robot (:func:`shipped_robots`); anything else is a path.

    Raises
    ------
    ValueError
        If there is no such robot or file, or the file is invalid.
    """
    if isinstance(spec, str):
        is_name = not spec.endswith(".toml") and "/" not in spec and os.sep not in spec \
            and (os.altsep is None or os.altsep not in spec)
        if is_name:
            if spec not in shipped_robots():
                raise ValueError(f"unknown robot {spec!r}: give a .toml file or one of the "
                                 f"shipped robots {', '.join(shipped_robots())}")
            return read_robot(shipped_robot_path(spec))
    elif not isinstance(spec, os.PathLike):
        raise ValueError(f"robot must be a shipped robot's name or a file path, got {spec!r}")
    path = Path(spec)
    if not path.exists() and path.stem in shipped_robots() and path.parent == Path("."):
        raise ValueError(f"{path}: no such robot file (the shipped robot is "
                         f"{path.stem!r}, without .toml)")
    return read_robot(path)
