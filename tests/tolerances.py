"""The one source of numerical tolerances for the test suite.

Each entry says what it bounds and why it is that size.
"""

#: Two evaluations of the same mathematics in floating point (e.g. compiled
#: vs. symbolic, closed form vs. model at well-conditioned points), relative.
EXACT = 1e-12
#: Central finite differences with step FD_STEP: truncation ~ h^2 |f'''|,
#: round-off ~ eps |f| / h; 1e-6 relative leaves margin for both.
FD_STEP = 1e-6
FD = 1e-6
#: Gauss-Legendre quadrature of the default order against a closed form at
#: bends up to ~115 deg (its error there is ~1e-9), relative.
QUADRATURE = 1e-8
#: Length of an arc measured as a polyline of 4000 chords, relative: each chord of
#: angle u is short by u^2/24, so ~6e-9 at a 1.5 rad bend; 1e-7 leaves margin.
POLYLINE_ARC = 1e-7
#: Convergence criterion for the default quadrature order (docs/MODEL.md).
QUADRATURE_CONVERGED = 1e-9
#: Relative drift of total energy allowed in a 1e-12-tolerance CVODES run.
ENERGY_DRIFT = 1e-7
#: Position [m] and force [N] agreement of the default fixed-step simulation with
#: a tight-tolerance reference (issue: 1e-4 m and 1e-3 N).
SIM_POSITION = 1e-4
SIM_FORCE = 1e-3
#: Residual of the static balance tau = G(q) + J^T (F_wall - f_dist) of a loop run
#: to rest, relative to max |tau|: the loop is still settling (~1e-5 after 4 s).
STATIC_BALANCE = 1e-4


def assert_close(actual, expected, rel, what="", scale=None):
    """Entry-wise ``|actual - expected| <= rel * scale``, ``scale = max|expected|`` by default.

    Entry-wise relative error is meaningless for entries that are zero up to
    round-off (an inertia coupling at the straight pose, say), so the bound
    scales with the largest entry of ``expected``, or with the given ``scale``
    where ``expected`` itself vanishes (C at the straight pose: pass |M| |qd|).
    """
    import numpy as np

    a, b = np.asarray(actual, dtype=float), np.asarray(expected, dtype=float)
    assert a.shape == b.shape, f"{what}: shape {a.shape} != {b.shape}"
    assert np.all(np.isfinite(a)), f"{what}: non-finite entries"
    scale = max(float(np.max(np.abs(b))) if scale is None else float(scale), 1e-300)
    err = float(np.max(np.abs(a - b))) / scale
    assert err <= rel, f"{what}: relative error {err:.3e} > {rel:.1e}"
