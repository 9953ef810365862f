"""Physical parameters of a multi-section tendon-driven continuum robot.

Everything here is SI: metres, kilograms, seconds, radians, newtons, pascals.
Parameters are frozen dataclasses validated on construction, so an invalid
robot cannot exist; ``dataclasses.replace`` re-runs the validation.

The *runtime* parameters (everything physical) are flattened into one vector
``p`` by :meth:`RobotParams.to_vector`; the compiled functions take ``p`` as an
input so a robot can be changed without recompiling.  The *structure* (number
of sections and of disks per section, the backbone count, the tendons) is fixed
when the model is built.

A robot can also be read from and written to a TOML description file
(:meth:`RobotParams.from_toml`, :meth:`RobotParams.to_toml`;
docs/ROBOT_FILES.md, :mod:`contirobot_casadi.robot_files`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

#: Backbones per section of the paper's robot: one primary and three secondary
#: (rod) backbones; the default of :attr:`SectionParams.backbone_count`.
N_BACKBONES = 4
#: Secondary backbones (rods) per section of the paper's robot.
N_TENDONS = 3
#: What a tendon is (:attr:`TendonParams.kind`): a cable that can only pull, or a
#: push-pull secondary backbone.
TENDON_KINDS = ("tendon", "rod")
#: How a tendon runs (:attr:`TendonParams.path`): straight between the holes of
#: consecutive disks, or on an arc parallel to the backbone (the paper's eq. 6).
TENDON_PATHS = ("straight", "arc")


def round_section(diameter: float, inner_diameter: float = 0.0) -> tuple[float, float]:
    """Area [m^2] and second moment of area [m^4] of a round rod or tube.

    The one place these formulas live, so a section built from a diameter in
    Python and one read from a robot file have bit-identical parameters.
    """
    return (math.pi * (diameter ** 2 - inner_diameter ** 2) / 4.0,
            math.pi * (diameter ** 4 - inner_diameter ** 4) / 64.0)


def _check_int(owner: str, name: str, value: object, minimum: int) -> int:
    """Return ``value`` as an int or raise a ``ValueError`` naming the field."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{owner}.{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_real(owner: str, name: str, value: object, *, positive: bool = False,
                nonnegative: bool = False) -> float:
    """Return ``value`` as a float or raise a ``ValueError`` naming the field."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ValueError(f"{owner}.{name} must be a real number, got {value!r}")
    v = float(value)
    if not math.isfinite(v):
        raise ValueError(f"{owner}.{name} must be finite, got {v!r}")
    if positive and v <= 0.0:
        raise ValueError(f"{owner}.{name} must be > 0, got {v!r}")
    if nonnegative and v < 0.0:
        raise ValueError(f"{owner}.{name} must be >= 0, got {v!r}")
    return v


@dataclass(frozen=True)
class BackboneParams:
    """The backbones of one section: ``count`` identical elastic rods that bend together.

    Parameters
    ----------
    count : int
        Number of backbones ``n_b >= 1`` (the paper's robot: 4, the primary one and
        its three rods; a tendon-driven robot: usually 1).
    area : float
        Cross-section area ``A`` of one backbone [m^2].
    second_moment : float
        Second moment of area ``I_a`` of one backbone about a bending axis [m^4].
    youngs_modulus : float
        Young's modulus ``E`` [Pa]; 0 gives no bending stiffness.
    density : float
        Density ``rho`` [kg/m^3].
    """

    count: int
    area: float
    second_moment: float
    youngs_modulus: float
    density: float

    def __post_init__(self) -> None:
        own = "BackboneParams"
        _check_int(own, "count", self.count, 1)
        for name in ("area", "second_moment", "density"):
            _check_real(own, name, getattr(self, name), positive=True)
        _check_real(own, "youngs_modulus", self.youngs_modulus, nonnegative=True)

    @classmethod
    def round(cls, diameter: float, *, count: int, youngs_modulus: float, density: float,
              inner_diameter: float = 0.0) -> "BackboneParams":
        """Backbones that are solid rods (or tubes) of the given diameters [m]."""
        d = _check_real("BackboneParams", "diameter", diameter, positive=True)
        di = _check_real("BackboneParams", "inner_diameter", inner_diameter, nonnegative=True)
        if di >= d:
            raise ValueError(f"BackboneParams.inner_diameter ({di!r} m) must be smaller than "
                             f"the diameter ({d!r} m)")
        area, second_moment = round_section(d, di)
        return cls(count=count, area=area, second_moment=second_moment,
                   youngs_modulus=youngs_modulus, density=density)

    @property
    def mass_per_length(self) -> float:
        """Mass of all ``count`` backbones per unit length [kg/m]."""
        return self.count * self.density * self.area

    @property
    def flexural_rigidity(self) -> float:
        """Bending stiffness ``n_b E I_a`` of all backbones together [N m^2]."""
        return self.count * self.youngs_modulus * self.second_moment


@dataclass(frozen=True)
class SectionParams:
    """One constant-curvature section.

    The defaults are the project's default section (docs/MODEL.md: the paper gives
    no physical parameters): a 5 cm section of four NiTi backbones of 0.6 mm
    diameter and five 2 g disks.

    Parameters
    ----------
    length : float
        Arc length ``L_i`` of the primary backbone [m].
    n_disks : int
        Number of disks ``m_i``, at arc lengths ``k L_i / m_i``, ``k = 1..m_i``
        (structural: fixed when the model is built).
    disk_mass : float
        Mass ``m_D`` of one disk [kg].
    disk_inertia : float
        Moment of inertia ``I_D`` of one disk about its two bending axes [kg m^2].
    disk_polar_inertia : float or None
        Polar moment ``I_p`` of one disk, about the backbone [kg m^2]; ``None`` (the
        default) means ``2 I_D``, a thin disk.  A rigid body needs ``I_p <= 2 I_D``.
    pitch_radius : float
        Distance ``r_d`` of the secondary backbones (and, by default, of the tendon
        holes) from the primary backbone [m].
    tendon_spacing : float
        Angle ``beta`` between consecutive secondary backbones on a disk [rad]:
        the built-in three rods of the paper's robot (kinematics.tendon_lengths).
        Not part of the robot file format, which lists every tendon instead.
    backbone_area : float
        Cross-section area ``A`` of one backbone [m^2].
    backbone_second_moment : float
        Second moment of area ``I_a`` of one backbone [m^4].
    density : float
        Backbone density ``rho`` [kg/m^3].
    youngs_modulus : float
        Backbone Young's modulus ``E`` [Pa]; 0 gives a section with no
        bending stiffness.
    damping_bend, damping_plane : float
        Viscous damping of the bending rate ``thetad_i`` and of the bending plane's
        sideways rate ``theta_i Phid_i`` [N m s/rad], dissipating
        ``1/2 (d_bend thetad^2 + d_plane theta^2 Phid^2)`` (docs/MODEL.md; default 0:
        the paper neglects friction).
    backbone_count : int
        Number ``n_b >= 1`` of identical backbones (structural; default 4, the
        paper's primary backbone and its three rods).  :attr:`backbone` groups it
        with the four backbone fields above.
    """

    length: float = 0.05
    n_disks: int = 5
    disk_mass: float = 2e-3
    disk_inertia: float = 5e-8
    pitch_radius: float = 3e-3
    tendon_spacing: float = 2.0 * math.pi / 3.0
    backbone_area: float = round_section(0.6e-3)[0]
    backbone_second_moment: float = round_section(0.6e-3)[1]
    density: float = 6450.0
    youngs_modulus: float = 60e9
    damping_bend: float = 0.0
    damping_plane: float = 0.0
    backbone_count: int = N_BACKBONES
    disk_polar_inertia: float | None = None

    #: Names of the runtime parameters of one section, in ``p`` order.
    RUNTIME_FIELDS = ("length", "backbone_area", "backbone_second_moment", "density",
                      "youngs_modulus", "pitch_radius", "tendon_spacing", "disk_mass",
                      "disk_inertia", "damping_bend", "damping_plane", "disk_polar_inertia")

    def __post_init__(self) -> None:
        own = "SectionParams"
        positive = {"length", "backbone_area", "backbone_second_moment", "density",
                    "pitch_radius"}
        for name in self.RUNTIME_FIELDS:
            if name == "disk_polar_inertia" and self.disk_polar_inertia is None:
                continue
            _check_real(own, name, getattr(self, name), positive=name in positive,
                        nonnegative=name not in positive and name != "tendon_spacing")
        _check_int(own, "n_disks", self.n_disks, 0)
        _check_int(own, "backbone_count", self.backbone_count, 1)
        if self.polar_inertia > 2.0 * self.disk_inertia * (1.0 + 1e-12):
            raise ValueError(f"{own}.disk_polar_inertia ({self.polar_inertia!r} kg m^2) must "
                             f"be <= 2 disk_inertia ({2.0 * self.disk_inertia!r} kg m^2): no "
                             "rigid body has a larger polar moment")
        if self.pitch_radius >= self.length:
            raise ValueError(f"{own}.pitch_radius ({self.pitch_radius!r} m) must be smaller "
                             f"than the section length ({self.length!r} m)")

    @classmethod
    def with_round_backbone(cls, diameter: float, **kw: object) -> "SectionParams":
        """A section whose backbones are solid rods of the given ``diameter`` [m]."""
        d = _check_real("SectionParams", "diameter", diameter, positive=True)
        area, second_moment = round_section(d)
        return cls(backbone_area=area, backbone_second_moment=second_moment,
                   **kw)  # type: ignore[arg-type]

    @classmethod
    def with_backbone(cls, backbone: BackboneParams, **kw: object) -> "SectionParams":
        """A section with the given backbones; ``kw`` are the other fields."""
        if not isinstance(backbone, BackboneParams):
            raise ValueError(f"backbone must be a BackboneParams, got {backbone!r}")
        return cls(backbone_count=backbone.count, backbone_area=backbone.area,
                   backbone_second_moment=backbone.second_moment,
                   youngs_modulus=backbone.youngs_modulus, density=backbone.density,
                   **kw)  # type: ignore[arg-type]

    @property
    def backbone(self) -> BackboneParams:
        """The section's backbones (count, area, second moment, modulus, density)."""
        return BackboneParams(count=self.backbone_count, area=self.backbone_area,
                              second_moment=self.backbone_second_moment,
                              youngs_modulus=self.youngs_modulus, density=self.density)

    @property
    def polar_inertia(self) -> float:
        """The disk's polar moment ``I_p`` [kg m^2]: ``disk_polar_inertia``, or ``2 I_D``."""
        return 2.0 * float(self.disk_inertia) if self.disk_polar_inertia is None \
            else float(self.disk_polar_inertia)

    def runtime_value(self, name: str) -> float:
        """The value of runtime field ``name`` as it enters ``p`` (defaults resolved)."""
        return self.polar_inertia if name == "disk_polar_inertia" else float(getattr(self, name))

    @property
    def mass(self) -> float:
        """Total mass of the section: backbones and disks [kg]."""
        return self.backbone_count * self.density * self.backbone_area * self.length \
            + self.n_disks * self.disk_mass

    @property
    def bending_stiffness(self) -> float:
        """Joint stiffness ``n_b E I_a / L`` of the bending angle [N m/rad]."""
        return self.backbone_count * self.youngs_modulus * self.backbone_second_moment \
            / self.length


@dataclass(frozen=True)
class TendonParams:
    """One tendon (or push-pull rod): where its holes are and which sections it spans.

    Tendons are massless; a rod's mass is that of one of its sections'
    backbones (``backbone_count`` counts the rods of the paper's robot).  Sections
    are numbered from 1 here, as in the robot file.

    Parameters
    ----------
    angle_deg : float
        Angle of its holes in the disk frame, counter-clockwise about the local z
        axis (the backbone tangent) from the local x axis [deg].  Disk frames do
        not twist along the backbone; at the base the local x axis is the base
        frame's (docs/ROBOT_FILES.md, "Angles and frames").
    end_section : int
        The section (1-based) at whose last disk the tendon ends, fixed.
    start_section : int
        The first section (1-based) it runs through; default 1, from the base.
    radius : float or None
        Distance of its holes from the backbone [m]; None (default): the
        ``pitch_radius`` of each section it passes.
    kind : {"tendon", "rod"}
        "tendon" (default) pulls only; "rod" is a push-pull secondary backbone.
    path : {"straight", "arc"} or None
        "straight": straight between the holes of consecutive disks; "arc":
        parallel to the backbone at constant distance (the paper's eq. 6).  None
        (default) picks "straight" for a tendon and "arc" for a rod.
    """

    angle_deg: float
    end_section: int
    start_section: int = 1
    radius: float | None = None
    kind: str = "tendon"
    path: str | None = None

    def __post_init__(self) -> None:
        own = "TendonParams"
        object.__setattr__(self, "angle_deg", _check_real(own, "angle_deg", self.angle_deg))
        _check_int(own, "end_section", self.end_section, 1)
        _check_int(own, "start_section", self.start_section, 1)
        if self.start_section > self.end_section:
            raise ValueError(f"{own}.start_section ({self.start_section}) must be <= "
                             f"end_section ({self.end_section})")
        if self.radius is not None:
            object.__setattr__(self, "radius",
                               _check_real(own, "radius", self.radius, positive=True))
        if self.kind not in TENDON_KINDS:
            raise ValueError(f"{own}.kind must be one of {TENDON_KINDS}, got {self.kind!r}")
        if self.path is None:
            object.__setattr__(self, "path", "arc" if self.kind == "rod" else "straight")
        if self.path not in TENDON_PATHS:
            raise ValueError(f"{own}.path must be one of {TENDON_PATHS}, got {self.path!r}")

    @property
    def angle(self) -> float:
        """Hole angle [rad]."""
        return math.radians(self.angle_deg)

    @property
    def section_indices(self) -> range:
        """0-based indices of the sections it runs through, base to tip."""
        return range(self.start_section - 1, self.end_section)

    def radius_in(self, section: SectionParams) -> float:
        """Hole distance from the backbone in ``section`` [m] (its own, or the pitch radius)."""
        return section.pitch_radius if self.radius is None else self.radius


def paper_rods(sections: Sequence[SectionParams]) -> tuple[TendonParams, ...]:
    """The paper's actuators: three arc rods per section, only in their own section.

    Rod ``j = 0, 1, 2`` of section ``i`` sits at the angle ``-j beta`` (mod 360 deg,
    rounded to 1e-9 deg, so 0, 240, 120 for beta = 120 deg) at the pitch radius:
    with a hole at angle ``alpha`` a section bent by ``theta`` in the plane at
    ``Phi`` shortens an arc rod by ``r theta cos(Phi - alpha)``, so these give
    the built-in lengths ``L - r theta cos(Phi + j beta)`` in today's order.
    """
    rods = []
    for i, sec in enumerate(sections):
        for j in range(N_TENDONS):
            angle = round((-j * math.degrees(sec.tendon_spacing)) % 360.0, 9) % 360.0
            rods.append(TendonParams(angle_deg=angle, start_section=i + 1, end_section=i + 1,
                                     kind="rod", path="arc"))
    return tuple(rods)


@dataclass(frozen=True)
class RobotParams:
    """A robot: its sections, base to tip, gravity, and its tendons.

    Parameters
    ----------
    sections : tuple of SectionParams
        The ``n >= 1`` sections, base to tip.
    gravity : tuple of 3 floats
        Gravitational acceleration in the base frame [m/s^2]; the paper's is
        ``(9.81, 0, 0)`` (along +x).
    tendons : tuple of TendonParams or None
        The actuators in input order (the order of tensions).  None (default):
        the paper's three arc rods per section (:func:`paper_rods`); ``()``: none.
    name : str
        A one-line name for reports; default ``""``.
    """

    sections: tuple[SectionParams, ...] = field(
        default_factory=lambda: (SectionParams(), SectionParams()))
    gravity: tuple[float, float, float] = (9.81, 0.0, 0.0)
    tendons: tuple[TendonParams, ...] | None = None
    name: str = ""

    def __post_init__(self) -> None:
        secs = self.sections
        if isinstance(secs, SectionParams) or not isinstance(secs, (tuple, list)):
            raise ValueError(f"RobotParams.sections must be a tuple of SectionParams, got {secs!r}")
        if len(secs) == 0:
            raise ValueError("RobotParams.sections is empty: a robot needs at least one section")
        for i, s in enumerate(secs):
            if not isinstance(s, SectionParams):
                raise ValueError(f"RobotParams.sections[{i}] must be a SectionParams, got {s!r}")
        object.__setattr__(self, "sections", tuple(secs))
        g = self.gravity
        try:
            g_list = list(g)  # type: ignore[arg-type]
        except TypeError:
            raise ValueError(f"RobotParams.gravity must be 3 numbers, got {g!r}") from None
        if len(g_list) != 3:
            raise ValueError(f"RobotParams.gravity must have 3 components, got {len(g_list)}: {g!r}")
        object.__setattr__(self, "gravity", tuple(
            _check_real("RobotParams", f"gravity[{k}]", v) for k, v in enumerate(g_list)))
        self._check_tendons()
        if not isinstance(self.name, str) or any(ord(c) < 32 or ord(c) == 127 for c in self.name):
            raise ValueError(f"RobotParams.name must be a one-line string, got {self.name!r}")

    def _check_tendons(self) -> None:
        tendons = self.tendons
        if tendons is None:
            object.__setattr__(self, "tendons", paper_rods(self.sections))
            return
        if isinstance(tendons, TendonParams) or not isinstance(tendons, (tuple, list)):
            raise ValueError(f"RobotParams.tendons must be a tuple of TendonParams, "
                             f"got {tendons!r}")
        n = len(self.sections)
        for k, t in enumerate(tendons):
            own = f"RobotParams.tendons[{k}]"
            if not isinstance(t, TendonParams):
                raise ValueError(f"{own} must be a TendonParams, got {t!r}")
            if t.end_section > n:
                raise ValueError(f"{own}.end_section is {t.end_section}, but the robot has {n} "
                                 f"section(s) (numbered from 1; tendons=None gives the paper's "
                                 f"rods for these sections)")
            end = self.sections[t.end_section - 1]
            if t.path == "straight" and end.n_disks == 0:
                raise ValueError(f"{own} runs straight between disks and ends at the last disk "
                                 f"of section {t.end_section}, which has n_disks = 0")
            if t.radius is not None:
                for i in t.section_indices:
                    if t.radius >= self.sections[i].length:
                        raise ValueError(f"{own}.radius ({t.radius!r} m) must be smaller than "
                                         f"the length of section {i + 1} "
                                         f"({self.sections[i].length!r} m)")
        object.__setattr__(self, "tendons", tuple(tendons))

    @classmethod
    def paper(cls) -> "RobotParams":
        """The default two-section robot (our parameters, docs/MODEL.md; the paper gives none).

        Also shipped as the robot file ``paper`` (docs/ROBOT_FILES.md).
        """
        return cls(name="paper")

    @classmethod
    def uniform(cls, n_sections: int, section: SectionParams | None = None,
                gravity: Sequence[float] = (9.81, 0.0, 0.0)) -> "RobotParams":
        """``n_sections`` identical sections (default: the default section), the paper's rods."""
        if isinstance(n_sections, bool) or not isinstance(n_sections, (int, np.integer)) \
                or n_sections < 1:
            raise ValueError(f"n_sections must be an integer >= 1, got {n_sections!r}")
        return cls(sections=(section or SectionParams(),) * int(n_sections),
                   gravity=tuple(gravity))  # type: ignore[arg-type]

    @classmethod
    def from_toml(cls, path: str | os.PathLike) -> "RobotParams":
        """Read a robot description file (docs/ROBOT_FILES.md).

        Raises
        ------
        ValueError
            Naming the file, the table, the key and what was expected, for any
            syntax error, unknown or missing key, or invalid value.
        """
        from .robot_files import read_robot

        return read_robot(path)

    def to_toml(self, path: str | os.PathLike) -> None:
        """Write this robot as a description file (atomically); ``from_toml`` reads it back equal.

        Raises
        ------
        ValueError
            If the robot has a field the file format cannot hold (a non-default
            ``tendon_spacing``).
        """
        from .robot_files import write_robot

        write_robot(self, path)

    @property
    def n_sections(self) -> int:
        """Number of sections ``n``."""
        return len(self.sections)

    @property
    def n_tendons(self) -> int:
        """Number of tendons and rods (the length of a tension vector)."""
        return len(self.tendons)  # type: ignore[arg-type]

    @property
    def disks(self) -> tuple[int, ...]:
        """Disks per section (structural)."""
        return tuple(s.n_disks for s in self.sections)

    @property
    def backbone_counts(self) -> tuple[int, ...]:
        """Backbones per section (structural)."""
        return tuple(s.backbone_count for s in self.sections)

    @property
    def has_paper_rods(self) -> bool:
        """Whether the tendons are exactly :func:`paper_rods` of these sections.

        Then the model takes the rods' angles from the runtime ``tendon_spacing``
        (``-j beta``), as the paper's eq. 6 does, instead of from their fixed
        ``angle_deg`` (the same numbers for the robot's own ``p``).
        """
        return self.tendons == paper_rods(self.sections)

    def subdivided(self, k: int) -> "RobotParams":
        """The same physical robot with each section split into ``k`` equal sections.

        Each sub-section has length ``L / k`` and ``n_disks / k`` disks (so the disks
        stay where they are; the last disk of a section is the last one of its last
        sub-section), the same backbones, disks and pitch radius, and damping
        ``k d`` (so that ``k`` sub-sections each bent ``theta / k`` at the rate
        ``thetad / k`` dissipate what the section did).  Tendons keep their angles and
        radii and span the sub-sections of the sections they spanned (section ``s``
        becomes ``(s - 1) k + 1 .. s k``).  ``k = 1`` returns the robot itself.

        Raises
        ------
        ValueError
            If ``k`` is not an integer >= 1, does not divide the ``n_disks`` of a
            section that has disks, or makes a sub-section no longer than its
            pitch radius.
        """
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"subdivisions must be an integer >= 1, got {k!r}")
        k = int(k)
        if k == 1:
            return self
        for i, s in enumerate(self.sections):
            if s.n_disks % k:
                raise ValueError(f"subdivisions = {k} does not divide n_disks = {s.n_disks} of "
                                 f"section {i + 1}: the disks would not stay where they are")
            radii = [s.pitch_radius] + [t.radius for t in self.tendons  # type: ignore
                                        if t.radius is not None and i in t.section_indices]
            if max(radii) >= s.length / k:
                raise ValueError(f"subdivisions = {k} makes section {i + 1}'s sub-sections "
                                 f"{s.length / k!r} m long, not longer than its hole radius "
                                 f"{max(radii)!r} m")
        secs = tuple(replace(s, length=s.length / k, n_disks=s.n_disks // k,
                             damping_bend=k * s.damping_bend,
                             damping_plane=k * s.damping_plane)
                     for s in self.sections for _ in range(k))
        tendons = tuple(replace(t, start_section=(t.start_section - 1) * k + 1,
                                end_section=t.end_section * k)
                        for t in self.tendons)  # type: ignore[union-attr]
        return replace(self, sections=secs, tendons=tendons)

    def paper_layout_mismatch(self) -> str | None:
        """How this robot differs from the paper's layout, or None if it has it.

        The paper's layout is four backbones per section and exactly
        :func:`paper_rods`.  The model represents every robot (backbone counts
        and tendon routing are general); this says whether a robot is the
        paper's kind, e.g. to compare with the paper's figures.
        """
        for i, s in enumerate(self.sections):
            if s.backbone_count != N_BACKBONES:
                return (f"section {i + 1} has {s.backbone_count} backbone(s); the paper's model "
                        f"has {N_BACKBONES} per section")
        rods = paper_rods(self.sections)
        if self.tendons != rods:
            return (f"its {self.n_tendons} tendon(s) are not the paper's three arc rods per "
                    f"section at angles -j*tendon_spacing and the pitch radius")
        return None

    def to_vector(self) -> np.ndarray:
        """The runtime parameter vector ``p`` (see :func:`param_names`)."""
        vals = [s.runtime_value(f) for s in self.sections for f in SectionParams.RUNTIME_FIELDS]
        return np.array(vals + list(self.gravity), dtype=float)

    def param_names(self) -> list[str]:
        """Names of the entries of :meth:`to_vector`, e.g. ``"sections[1].length"``."""
        return param_names(self.n_sections)

    def with_vector(self, p: Sequence[float]) -> "RobotParams":
        """A robot of the same structure (disks, backbone counts, tendons, name) whose
        runtime parameters are ``p``."""
        arr = np.asarray(p, dtype=float).ravel()
        n_expected = n_params(self.n_sections)
        if arr.size != n_expected:
            raise ValueError(f"p must have {n_expected} entries for {self.n_sections} "
                             f"section(s), got {arr.size}")
        k = len(SectionParams.RUNTIME_FIELDS)
        secs = []
        for i, s in enumerate(self.sections):
            vals = dict(zip(SectionParams.RUNTIME_FIELDS, arr[i * k:(i + 1) * k].tolist()))
            if s.disk_polar_inertia is None and vals["disk_polar_inertia"] == s.polar_inertia:
                vals["disk_polar_inertia"] = None  # still the default 2 I_D
            secs.append(replace(s, **vals))
        return replace(self, sections=tuple(secs), gravity=tuple(arr[-3:].tolist()))


def n_params(n_sections: int) -> int:
    """Length of the runtime parameter vector ``p`` for ``n_sections`` sections."""
    return n_sections * len(SectionParams.RUNTIME_FIELDS) + 3


def param_names(n_sections: int) -> list[str]:
    """Names of the entries of ``p``: per-section fields, then ``gravity[0..2]``."""
    return [f"sections[{i}].{f}" for i in range(n_sections)
            for f in SectionParams.RUNTIME_FIELDS] + [f"gravity[{k}]" for k in range(3)]


__all__ = ["N_BACKBONES", "N_TENDONS", "TENDON_KINDS", "TENDON_PATHS", "BackboneParams",
           "SectionParams", "TendonParams", "RobotParams", "SymbolicParams", "n_params",
           "param_names", "paper_rods", "round_section"]


class SymbolicParams:
    """Named view of a symbolic (or numeric) parameter vector ``p``.

    ``SymbolicParams(p, n).section(i).length`` is the entry of ``p`` that holds
    section ``i``'s length; ``.gravity`` is the 3-vector of gravity.  It is how
    the model builders read ``p`` without index arithmetic.  The structural
    ``backbone_counts`` (default: the paper's 4 per section) are carried along as
    ``.section(i).backbone_count`` (an int, not an entry of ``p``).
    """

    def __init__(self, p, n_sections: int,  # noqa: ANN001 - casadi SX/MX/DM
                 backbone_counts: Sequence[int] | None = None) -> None:
        if p.numel() != n_params(n_sections):
            raise ValueError(f"p must have {n_params(n_sections)} entries for {n_sections} "
                             f"section(s), got {p.numel()}")
        counts = (N_BACKBONES,) * n_sections if backbone_counts is None \
            else tuple(backbone_counts)
        if len(counts) != n_sections:
            raise ValueError(f"backbone_counts must have {n_sections} entries, got {counts!r}")
        for i, c in enumerate(counts):
            _check_int("SymbolicParams", f"backbone_counts[{i}]", c, 1)
        self.p = p
        self.n_sections = n_sections
        k = len(SectionParams.RUNTIME_FIELDS)
        # The backbone count is structural (a Python int in the expressions), not in p.
        self._sections = [
            _Namespace({**{f: p[i * k + j] for j, f in enumerate(SectionParams.RUNTIME_FIELDS)},
                        "backbone_count": int(counts[i])})
            for i in range(n_sections)]
        self.gravity = p[n_sections * k:n_sections * k + 3]

    def section(self, i: int) -> "_Namespace":
        """Runtime parameters of section ``i`` (0-based) as attributes."""
        return self._sections[i]


class _Namespace:
    def __init__(self, values: dict) -> None:
        self.__dict__.update(values)
