"""Physical parameters of a multi-section tendon-driven continuum robot.

Everything here is SI: metres, kilograms, seconds, radians, newtons, pascals.
Parameters are frozen dataclasses validated on construction, so an invalid
robot cannot exist; ``dataclasses.replace`` re-runs the validation.

The *runtime* parameters (everything physical) are flattened into one vector
``p`` by :meth:`RobotParams.to_vector`; the compiled functions take ``p`` as an
input so a robot can be changed without recompiling.  The *structure* (number
of sections and of disks per section) is fixed when the model is built.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

#: Backbones per section: one primary and three secondary (tendon) backbones.
N_BACKBONES = 4
#: Secondary backbones (tendons) per section.
N_TENDONS = 3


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
        Distance ``r_d`` of the secondary backbones from the primary one [m].
    tendon_spacing : float
        Angle ``beta`` between consecutive secondary backbones on a disk [rad].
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
    """

    length: float = 0.05
    n_disks: int = 5
    disk_mass: float = 2e-3
    disk_inertia: float = 5e-8
    pitch_radius: float = 3e-3
    tendon_spacing: float = 2.0 * math.pi / 3.0
    backbone_area: float = math.pi * 0.6e-3 ** 2 / 4.0
    backbone_second_moment: float = math.pi * 0.6e-3 ** 4 / 64.0
    density: float = 6450.0
    youngs_modulus: float = 60e9
    damping_bend: float = 0.0
    damping_plane: float = 0.0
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
        if self.polar_inertia > 2.0 * self.disk_inertia * (1.0 + 1e-12):
            raise ValueError(f"{own}.disk_polar_inertia ({self.polar_inertia!r} kg m^2) must "
                             f"be <= 2 disk_inertia ({2.0 * self.disk_inertia!r} kg m^2): no "
                             "rigid body has a larger polar moment")
        n = self.n_disks
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 0:
            raise ValueError(f"{own}.n_disks must be an integer >= 0, got {n!r}")
        if self.pitch_radius >= self.length:
            raise ValueError(f"{own}.pitch_radius ({self.pitch_radius!r} m) must be smaller "
                             f"than the section length ({self.length!r} m)")

    @classmethod
    def with_round_backbone(cls, diameter: float, **kw: object) -> "SectionParams":
        """A section whose backbones are solid rods of the given ``diameter`` [m]."""
        d = _check_real("SectionParams", "diameter", diameter, positive=True)
        return cls(backbone_area=math.pi * d ** 2 / 4.0,
                   backbone_second_moment=math.pi * d ** 4 / 64.0, **kw)  # type: ignore[arg-type]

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
        return N_BACKBONES * self.density * self.backbone_area * self.length \
            + self.n_disks * self.disk_mass

    @property
    def bending_stiffness(self) -> float:
        """Joint stiffness ``n_b E I_a / L`` of the bending angle [N m/rad]."""
        return N_BACKBONES * self.youngs_modulus * self.backbone_second_moment / self.length


@dataclass(frozen=True)
class RobotParams:
    """A robot: its sections, base to tip, and gravity.

    Parameters
    ----------
    sections : tuple of SectionParams
        The ``n >= 1`` sections, base to tip.
    gravity : tuple of 3 floats
        Gravitational acceleration in the base frame [m/s^2]; the paper's is
        ``(9.81, 0, 0)`` (along +x).
    """

    sections: tuple[SectionParams, ...] = field(
        default_factory=lambda: (SectionParams(), SectionParams()))
    gravity: tuple[float, float, float] = (9.81, 0.0, 0.0)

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

    @classmethod
    def paper(cls) -> "RobotParams":
        """The default two-section robot (our parameters, docs/MODEL.md; the paper gives none)."""
        return cls()

    @classmethod
    def uniform(cls, n_sections: int, section: SectionParams | None = None,
                gravity: Sequence[float] = (9.81, 0.0, 0.0)) -> "RobotParams":
        """``n_sections`` identical sections (default: the default section)."""
        if isinstance(n_sections, bool) or not isinstance(n_sections, (int, np.integer)) \
                or n_sections < 1:
            raise ValueError(f"n_sections must be an integer >= 1, got {n_sections!r}")
        return cls(sections=(section or SectionParams(),) * int(n_sections),
                   gravity=tuple(gravity))  # type: ignore[arg-type]

    @property
    def n_sections(self) -> int:
        """Number of sections ``n``."""
        return len(self.sections)

    @property
    def disks(self) -> tuple[int, ...]:
        """Disks per section (structural)."""
        return tuple(s.n_disks for s in self.sections)

    def to_vector(self) -> np.ndarray:
        """The runtime parameter vector ``p`` (see :func:`param_names`)."""
        vals = [s.runtime_value(f) for s in self.sections for f in SectionParams.RUNTIME_FIELDS]
        return np.array(vals + list(self.gravity), dtype=float)

    def param_names(self) -> list[str]:
        """Names of the entries of :meth:`to_vector`, e.g. ``"sections[1].length"``."""
        return param_names(self.n_sections)

    def with_vector(self, p: Sequence[float]) -> "RobotParams":
        """A robot of the same structure whose runtime parameters are ``p``."""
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
            secs.append(SectionParams(n_disks=s.n_disks, **vals))
        return RobotParams(sections=tuple(secs), gravity=tuple(arr[-3:].tolist()))  # type: ignore[arg-type]


def n_params(n_sections: int) -> int:
    """Length of the runtime parameter vector ``p`` for ``n_sections`` sections."""
    return n_sections * len(SectionParams.RUNTIME_FIELDS) + 3


def param_names(n_sections: int) -> list[str]:
    """Names of the entries of ``p``: per-section fields, then ``gravity[0..2]``."""
    return [f"sections[{i}].{f}" for i in range(n_sections)
            for f in SectionParams.RUNTIME_FIELDS] + [f"gravity[{k}]" for k in range(3)]


__all__ = ["N_BACKBONES", "N_TENDONS", "SectionParams", "RobotParams", "SymbolicParams", "n_params",
           "param_names"]


class SymbolicParams:
    """Named view of a symbolic (or numeric) parameter vector ``p``.

    ``SymbolicParams(p, n).section(i).length`` is the entry of ``p`` that holds
    section ``i``'s length; ``.gravity`` is the 3-vector of gravity.  It is how
    the model builders read ``p`` without index arithmetic.
    """

    def __init__(self, p, n_sections: int) -> None:  # noqa: ANN001 - casadi SX/MX/DM
        if p.numel() != n_params(n_sections):
            raise ValueError(f"p must have {n_params(n_sections)} entries for {n_sections} "
                             f"section(s), got {p.numel()}")
        self.p = p
        self.n_sections = n_sections
        k = len(SectionParams.RUNTIME_FIELDS)
        self._sections = [
            _Namespace({f: p[i * k + j] for j, f in enumerate(SectionParams.RUNTIME_FIELDS)})
            for i in range(n_sections)]
        self.gravity = p[n_sections * k:n_sections * k + 3]

    def section(self, i: int) -> "_Namespace":
        """Runtime parameters of section ``i`` (0-based) as attributes."""
        return self._sections[i]


class _Namespace:
    def __init__(self, values: dict) -> None:
        self.__dict__.update(values)
