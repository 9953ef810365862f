"""contirobot_casadi: multi-section tendon-driven continuum robots (PCC) in CasADi.

The model (kinematics, Jacobians, M, C, G) is built once as CasADi expressions
(:func:`build_model`), code-generated to a C shared library
(:mod:`contirobot_casadi.codegen`), and driven by compiled fixed-step
integrators and force controllers (:mod:`contirobot_casadi.experiments`).
"""

from .model import Model, build_model
from .parameters import RobotParams, SectionParams

__version__ = "0.1.0"

__all__ = ["Model", "RobotParams", "SectionParams", "build_model", "__version__"]
