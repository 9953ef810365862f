"""Fixed-step integrators as CasADi functions, for code generation.

Each builder turns a right-hand side ``F(t, s, u, P) -> ds/dt`` (``u`` an input
held over the step, ``P`` parameters) into a step function on the augmented
state ``ts = [t; s]``::

    step(ts, u, P, h) -> ts_next

built from MX calls to ``F`` (and to its Jacobian), so the generated C calls
the right-hand side as a function instead of inlining it at every stage.
:func:`multistep` then folds many steps into one function (a C loop).
:func:`split_step_functions` gives the implicit methods' step as two functions, its
Newton matrix and its stages, so that a driver can keep the matrix over several steps
(``SimOptions.newton_reuse``; the C driver ``runtime/loop_reuse.c``).

Methods
-------
``rk4``
    Classical explicit Runge-Kutta, order 4.  Stable only for ``h |lambda| < 2.8``:
    the paper's compliance loop needs ``h < ~8e-5 s``.
``sdirk3``
    Alexander's 3-stage, order-3, L-stable, stiffly accurate SDIRK.  Each
    stage is solved by simplified Newton iterations on ``W = I - h gamma dF/ds``
    with the Jacobian taken once per step (CasADi-derived) at the first
    stage's starting point ``(t + c_1 h, s)``; ``newton_iters`` iterations per
    stage.  One generated SX function returns ``F`` there (the first stage's
    first residual) together with ``W^-1``: the right-hand side's
    subexpressions are shared with its Jacobian, and the inverse is
    straight-line code from a Householder QR of ``W`` written out in SX
    (:func:`householder_inverse`; the same algorithm as CasADi's run-time
    ``qr`` solver, without its sparse bookkeeping and per-column solves).
``sdirk3_id``
    The same SDIRK3, each stage solved for its acceleration ``a`` and controller
    state on the second-order (inverse-dynamics) residual
    ``M(q) a + bias(q, v) - tau`` with ``q, v`` following from ``a`` exactly:
    an ``(n_q + n_z)``-square Newton matrix ``M + h gamma dF/dv + (h gamma)^2 dF/dq``
    (plus the controller block) instead of the ``(2 n_q + n_z)``-square
    ``I - h gamma J`` through ``M^-1``.  Needs the loop's ``implicit`` function.
    Converged, its stages are sdirk3's; one iteration is ~18 % cheaper and, at the
    experiments' steps, as accurate as two of sdirk3 (BENCHMARKS.md), but less
    accurate than sdirk3's one iteration at large steps (``dt`` >= 0.02 s here).
``sdirk2_id``
    The 2-stage SDIRK2 (``gamma = 1 - 1/sqrt(2)``, L-stable, stiffly accurate, order 2)
    in the second-order form of ``sdirk3_id``: two residuals per iteration where
    SDIRK3 has three (BENCHMARKS.md, third pass).
``euler``
    Implicit (backward) Euler, order 1, L-stable; the same Newton machinery.
``esdirk3``
    Adaptive: Kennedy & Carpenter's ESDIRK3(2)4L[2]SA (the implicit table of
    ARK3(2)4L[2]SA), L-stable, stiffly accurate, order 3 with an embedded order-2
    error estimate, explicit first stage (:data:`ESDIRK3`).  It has no fixed step
    function here: its step-size control runs in the hand-written C driver
    ``runtime/esdirk_run.c`` (:mod:`contirobot_casadi.embedded`), on the loop's
    right-hand side and Jacobian.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca

# Alexander (1977): gamma is the root of x^3 - 3x^2 + 3x/2 - 1/6 in (1/6, 1/2).
_G = 0.43586652150845899942
_SDIRK3_A = ((_G, 0.0, 0.0),
             ((1 - _G) / 2, _G, 0.0),
             (-(6 * _G ** 2 - 16 * _G + 1) / 4, (6 * _G ** 2 - 20 * _G + 5) / 4, _G))
_SDIRK3_C = (_G, (1 + _G) / 2, 1.0)
# The 2-stage SDIRK2 with gamma = 1 - 1/sqrt(2): L-stable, stiffly accurate, order 2
# (Alexander 1977; Hairer & Wanner IV.6).
_G2 = 1 - 1 / math.sqrt(2)
_SDIRK2_A = ((_G2, 0.0), (1 - _G2, _G2))
_SDIRK2_C = (_G2, 1.0)


@dataclass(frozen=True)
class ButcherTableau:
    """An embedded ESDIRK tableau: ``A`` (lower triangular, explicit first row),
    ``b``, the embedded ``bhat`` and ``c``; ``order`` / ``embedded_order``."""

    A: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    bhat: tuple[float, ...]
    c: tuple[float, ...]
    order: int
    embedded_order: int

    @property
    def gamma(self) -> float:
        """The diagonal of the implicit stages."""
        return self.A[-1][-1]


# Kennedy & Carpenter (2003), ARK3(2)4L[2]SA, its implicit (ESDIRK) table; the rational
# numbers as published (SUNDIALS ARKODE: ARK324L2SA_DIRK_4_2_3).
_EG = 1767732205903 / 4055673282236
#: ESDIRK3(2)4L[2]SA: L-stable, stiffly accurate (b = the last row of A), order 3,
#: embedded order 2.  The C driver takes its numbers from here.
ESDIRK3 = ButcherTableau(
    A=((0.0, 0.0, 0.0, 0.0),
       (_EG, _EG, 0.0, 0.0),
       (2746238789719 / 10658868560708, -640167445237 / 6845629431997, _EG, 0.0),
       (1471266399579 / 7840856788654, -4482444167858 / 7529755066697,
        11266239266428 / 11593286722821, _EG)),
    b=(1471266399579 / 7840856788654, -4482444167858 / 7529755066697,
       11266239266428 / 11593286722821, _EG),
    bhat=(2756255671327 / 12835298489170, -10771552573575 / 22201958757719,
          9247589265047 / 10645013368117, 2193209047091 / 5459859503100),
    c=(0.0, 2 * _EG, 3 / 5, 1.0), order=3, embedded_order=2)

#: Integrators by name, with their order.
METHODS = {"rk4": 4, "sdirk3": 3, "sdirk3_id": 3, "sdirk2_id": 2, "euler": 1, "esdirk3": 3}
#: The methods solved in the second-order (inverse-dynamics) form: they need ``implicit``.
SECOND_ORDER = frozenset({"sdirk3_id", "sdirk2_id"})
#: The methods with step-size control (SimOptions.rtol/atol; dt is the first step).
ADAPTIVE = frozenset({"esdirk3"})


def _check(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"unknown integrator {method!r}; choose one of {sorted(METHODS)}")


def _check_iters(newton_iters: int) -> None:
    if isinstance(newton_iters, bool) or not isinstance(newton_iters, int) or newton_iters < 1:
        raise ValueError(f"newton_iters must be an integer >= 1, got {newton_iters!r}")


def step_function(rhs: ca.Function, method: str = "sdirk3", newton_iters: int = 2,
                  name: str = "step", implicit: ca.Function | None = None) -> ca.Function:
    """One fixed step of ``method`` for ``rhs(t, s, u, P)``.

    Parameters
    ----------
    rhs : casadi.Function
        ``(t, s, u, P) -> sdot``.
    method : str
        One of :data:`METHODS`.
    newton_iters : int
        Simplified-Newton iterations per implicit stage (>= 1).
    implicit : casadi.Function, optional
        ``(t, s, u, P, a) -> [M a + bias - tau; zdot]``, the second-order form of
        ``rhs`` for ``s = [q; qd; z]`` and an acceleration ``a`` (n_q,): required by
        the methods of :data:`SECOND_ORDER` (:func:`contirobot_casadi.loop.build_loop`
        makes it).

    Returns
    -------
    casadi.Function
        ``step(ts, u, P, h) -> ts_next`` with ``ts = [t; s]``.
    """
    _check(method)
    if method in ADAPTIVE:
        raise ValueError(f"method {method!r} is adaptive: it has no fixed step function (its "
                         "step-size control runs in the compiled loop's C driver)")
    _check_iters(newton_iters)
    ns = rhs.size1_in(1)
    ts = ca.MX.sym("ts", ns + 1)
    u = ca.MX.sym("u", rhs.sparsity_in(2))
    prm = ca.MX.sym("P", rhs.sparsity_in(3))
    h = ca.MX.sym("h")
    t, s = ts[0], ts[1:]

    def f(ti: ca.MX, si: ca.MX) -> ca.MX:
        return rhs(ti, si, u, prm)

    if method in SECOND_ORDER:
        if implicit is None:
            raise ValueError(f"method {method!r} needs the loop's implicit function")
        s_next = _sdirk_second_order(implicit, t, s, u, prm, h, newton_iters,
                                     *_tableau(method))
    elif method == "rk4":
        k1 = f(t, s)
        k2 = f(t + h / 2, s + h / 2 * k1)
        k3 = f(t + h / 2, s + h / 2 * k2)
        k4 = f(t + h, s + h * k3)
        s_next = s + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    else:
        a_tab, c_tab = _tableau(method)
        newton = _first_order_newton(rhs)
        f_first, w_inv = newton(t + c_tab[0] * h, s, u, prm, h * a_tab[0][0])
        s_next = _first_order_stages(f, a_tab, c_tab, t, s, h, w_inv, newton_iters, f_first)
    return ca.Function(name, [ts, u, prm, h], [ca.vertcat(_next_time(t, h), s_next)],
                       ["ts", "u", "P", "h"], ["ts_next"])


#: The methods whose Newton matrix may be kept over several steps (split_step_functions).
REUSABLE = frozenset({"sdirk3", "sdirk3_id", "sdirk2_id", "euler"})


def split_step_functions(rhs: ca.Function, method: str = "sdirk3", newton_iters: int = 2,
                         name: str = "step", implicit: ca.Function | None = None
                         ) -> tuple[ca.Function, ca.Function]:
    """:func:`step_function` split into its Newton matrix and its stages.

    The pair lets a driver keep ``W^-1`` over several steps (simplified Newton with a
    stale matrix, as CVODES does): the stages converge to the same solution with any
    nonsingular ``W`` close enough, only more slowly.

    Parameters
    ----------
    rhs, method, newton_iters, name, implicit
        As :func:`step_function`; ``method`` one of :data:`REUSABLE`.

    Returns
    -------
    newton : casadi.Function
        ``<name>_newton(ts, u, P, h) -> w_inv``, SX, ``w_inv`` dense ``(m, m)`` (read
        column-major): the inverse Newton matrix of the step from ``ts = [t; s]``,
        ``m = ns`` (sdirk3, euler) or ``n_q + n_z`` (:data:`SECOND_ORDER`).
    stages : casadi.Function
        ``<name>_stages(ts, u, P, h, w_inv) -> ts_next``: the step's stages, every one
        of their residuals evaluated (``newton_iters`` per stage).  With the ``w_inv``
        of ``newton`` at the same ``(ts, u, P, h)`` it is :func:`step_function` up to
        round-off; it costs one residual more (the one-function step shares its first
        residual with the matrix).
    """
    _check(method)
    if method not in REUSABLE:
        raise ValueError(f"method {method!r} has no Newton matrix to keep: a split step "
                         f"needs one of {sorted(REUSABLE)}")
    _check_iters(newton_iters)
    ns = rhs.size1_in(1)
    a_tab, c_tab = _tableau(method)
    if method in SECOND_ORDER:
        if implicit is None:
            raise ValueError(f"method {method!r} needs the loop's implicit function")
        newton = _id_newton(implicit, ns)
    else:
        newton = _first_order_newton(rhs)
    # The matrix as a pure SX function of the step's inputs (only W^-1 is kept: the
    # residual beside it is dead code here).
    ts_x, u_x = ca.SX.sym("ts", ns + 1), ca.SX.sym("u", rhs.sparsity_in(2))
    p_x, h_x = ca.SX.sym("P", rhs.sparsity_in(3)), ca.SX.sym("h")
    w_x = newton(ts_x[0] + c_tab[0] * h_x, ts_x[1:], u_x, p_x, h_x * a_tab[0][0])[1]
    newton_fn = ca.Function(f"{name}_newton", [ts_x, u_x, p_x, h_x], [ca.densify(w_x)],
                            ["ts", "u", "P", "h"], ["w_inv"])
    ts = ca.MX.sym("ts", ns + 1)
    u = ca.MX.sym("u", rhs.sparsity_in(2))
    prm = ca.MX.sym("P", rhs.sparsity_in(3))
    h = ca.MX.sym("h")
    w_inv = ca.MX.sym("w_inv", newton_fn.size_out(0))
    t, s = ts[0], ts[1:]
    if method in SECOND_ORDER:
        s_next = _id_stages(implicit, t, s, u, prm, h, h * a_tab[0][0], w_inv, newton_iters,
                            a_tab=a_tab, c_tab=c_tab)
    else:
        s_next = _first_order_stages(lambda ti, si: rhs(ti, si, u, prm), a_tab, c_tab, t, s,
                                     h, w_inv, newton_iters)
    stages_fn = ca.Function(f"{name}_stages", [ts, u, prm, h, w_inv],
                            [ca.vertcat(_next_time(t, h), s_next)],
                            ["ts", "u", "P", "h", "w_inv"], ["ts_next"])
    return newton_fn, stages_fn


def _next_time(t: ca.MX, h: ca.MX) -> ca.MX:
    """``t + h`` re-quantised to the step grid, so that thousands of steps do not drift
    off it (a wall that moves at t = 50 s moves at step 50 000 exactly)."""
    return (ca.floor(t / h + 0.5) + 1) * h


def _tableau(method: str) -> tuple[tuple[tuple[float, ...], ...], tuple[float, ...]]:
    """``(A, c)`` of the singly diagonally implicit methods (sdirk3, sdirk3_id, sdirk2_id,
    euler)."""
    if method == "sdirk2_id":
        return _SDIRK2_A, _SDIRK2_C
    return (_SDIRK3_A, _SDIRK3_C) if method in ("sdirk3", "sdirk3_id") else (((1.0,),), (1.0,))


def _first_order_newton(rhs: ca.Function) -> ca.Function:
    """``rhs_newton(t, s, u, P, hg) -> (f, W^-1)``, ``W = I - hg dF/ds`` (one SX function).

    f and W^-1 in one function: the Jacobian's code already evaluates f's
    subexpressions (8 extra SX instructions instead of a right-hand side
    call), and the written-out QR of the 8x8 W costs ~1.7k machine
    instructions where CasADi's run-time sparse QR and ns column solves
    cost ~19k (BENCHMARKS.md, "Where the step's time goes").  Not
    ca.solve on SX: its QR is far less accurate at cond(W) > 1e3.
    """
    ns = rhs.size1_in(1)
    t_s, s_s, u_s, p_s = (ca.SX.sym("t"), ca.SX.sym("s", ns),
                          ca.SX.sym("u", rhs.sparsity_in(2)),
                          ca.SX.sym("P", rhs.sparsity_in(3)))
    hg_s = ca.SX.sym("hg")
    f_s = rhs(t_s, s_s, u_s, p_s)
    w_s = ca.SX.eye(ns) - hg_s * ca.jacobian(f_s, s_s)
    return ca.Function("rhs_newton", [t_s, s_s, u_s, p_s, hg_s],
                       ca.cse([f_s, householder_inverse(w_s)]),
                       ["t", "s", "u", "P", "hg"], ["f", "w_inv"])


def _first_order_stages(f, a_tab, c_tab, t, s, h, w_inv, newton_iters,  # noqa: ANN001
                        f_first=None) -> ca.MX:  # noqa: ANN001
    """The stages of an SDIRK step on ``y = base + h gamma f(y)`` with a given ``W^-1``.

    ``f(ti, y)`` is the right-hand side; ``f_first``, if given, is its value at the
    first stage's predictor (the one-function step shares it with ``W``); otherwise
    every residual is evaluated.  Returns ``s_next``.
    """
    gamma = a_tab[0][0]
    ks: list[ca.MX] = []
    for i, row in enumerate(a_tab):
        base = s
        for j in range(i):
            base = base + h * row[j] * ks[j]
        ti = t + c_tab[i] * h
        # Predictor: the explicit part alone.  Extrapolating a stiff slope
        # (h * f with |f| ~ 1e4) throws Newton far off at large steps.
        y = base
        for it in range(newton_iters):
            # The first stage's first residual is at the Jacobian's point.
            fy = f_first if (i == 0 and it == 0 and f_first is not None) else f(ti, y)
            y = y - ca.mtimes(w_inv, y - base - h * gamma * fy)
        k_i = (y - base) / (h * gamma)  # the stage slope consistent with y
        ks.append(k_i)
    s_next = s
    for bj, kj in zip(a_tab[-1], ks):  # stiffly accurate: b = last row of A
        s_next = s_next + h * bj * kj
    return s_next


def _sdirk_second_order(implicit: ca.Function, t: ca.MX, s: ca.MX, u: ca.MX, prm: ca.MX,
                        h: ca.MX, newton_iters: int, a_tab=_SDIRK3_A,  # noqa: ANN001
                        c_tab=_SDIRK3_C) -> ca.MX:  # noqa: ANN001
    """The SDIRK step (tableau ``a_tab``, ``c_tab``; SDIRK3 by default) solved for each
    stage's acceleration and controller state.

    A stage ``y = base + h gamma f(y)`` of ``s = [q; v; z]`` is, exactly,
    ``v = v_b + h gamma a``, ``q = q_b + h gamma v`` and the ``n_q + n_z`` equations
    ``R(a, z) = [M(q) a + bias(q, v) - tau(q, v, z); z - z_b - h gamma zdot(q, v, z)] = 0``.
    Simplified Newton on ``R`` with ``W = dR/d(a, z)`` once per step, at the first stage's
    predictor (``a = 0``): its dynamics block is ``M + h gamma dF/dv + (h gamma)^2 dF/dq``
    with ``F = M a + bias - tau`` (directional derivatives of the inverse dynamics, never
    through ``M^-1``; forward or reverse mode, whichever gives the shorter code).  The
    stage slope is ``(v, a, (z - z_b) / (h gamma))``, consistent with the iterate.
    """
    newton = _id_newton(implicit, s.size1())
    hg = h * a_tab[0][0]
    r_first, w_inv = newton(t + c_tab[0] * h, s, u, prm, hg)
    return _id_stages(implicit, t, s, u, prm, h, hg, w_inv, newton_iters, r_first,
                      a_tab, c_tab)


def _id_residual(implicit, nq, ti, base, a, z, hg, ui, pi):  # noqa: ANN001, ANN202
    """``R(a, z)`` of a stage from ``base`` (SX or MX alike): see _sdirk_second_order."""
    bq, bv, bz = base[:nq], base[nq:2 * nq], base[2 * nq:]
    v = bv + hg * a
    out = implicit(ti, ca.vertcat(bq + hg * v, v, z), ui, pi, a)
    return ca.vertcat(out[:nq], z - bz - hg * out[nq:])


def _id_newton(implicit: ca.Function, ns: int) -> ca.Function:
    """``rhs_newton_id(t, s, u, P, hg) -> (r, W^-1)``: the residual ``R`` at the first
    stage's predictor (``a = 0``, ``z`` of ``s``) and the inverse of ``W = dR/d(a, z)``
    there, one SX function (forward or reverse mode, the shorter code)."""
    nq = implicit.size1_in(4)
    nz = ns - 2 * nq
    t_s, s_s = ca.SX.sym("t"), ca.SX.sym("s", ns)
    u_s, p_s = ca.SX.sym("u", implicit.sparsity_in(2)), ca.SX.sym("P", implicit.sparsity_in(3))
    hg_s, a_s, z_s = ca.SX.sym("hg"), ca.SX.sym("a", nq), ca.SX.sym("z", nz)
    x_s = ca.vertcat(a_s, z_s)
    r_s = _id_residual(implicit, nq, t_s, s_s, a_s, z_s, hg_s, u_s, p_s)
    ins = [t_s, s_s, u_s, p_s, hg_s]
    return cheapest([ca.Function("rhs_newton_id", ins, ca.cse(ca.substitute(
        [r_s, householder_inverse(w_s)], [a_s, z_s], [ca.DM.zeros(nq), s_s[2 * nq:]])),
        ["t", "s", "u", "P", "hg"], ["r", "w_inv"]) for w_s in _jacobians(r_s, x_s)])


def _id_stages(implicit, t, s, u, prm, h, hg, w_inv, newton_iters,  # noqa: ANN001
               r_first=None, a_tab=_SDIRK3_A, c_tab=_SDIRK3_C) -> ca.MX:  # noqa: ANN001
    """The SDIRK stages (tableau ``a_tab``, ``c_tab``; SDIRK3's three by default) in the
    second-order form with a given ``W^-1``.

    ``hg = h gamma``; ``r_first``, if given, is the residual at the first stage's predictor (the
    one-function step shares it with ``W``); otherwise every residual is evaluated.
    Returns ``s_next``.
    """
    nq = implicit.size1_in(4)
    ks: list[ca.MX] = []
    for i, row in enumerate(a_tab):
        base = s
        for j in range(i):
            base = base + h * row[j] * ks[j]
        bv, bz = base[nq:2 * nq], base[2 * nq:]
        ti = t + c_tab[i] * h
        # Predictor a = 0 (W's point at the first stage), z its explicit part.  The
        # previous stage's acceleration was tried: worse after one iteration in A.
        a, z = ca.MX.zeros(nq), bz
        for it in range(newton_iters):
            r = r_first if (i == 0 and it == 0 and r_first is not None) else \
                _id_residual(implicit, nq, ti, base, a, z, hg, u, prm)
            dx = ca.mtimes(w_inv, r)
            a, z = a - dx[:nq], z - dx[nq:]
        v = bv + hg * a
        ks.append(ca.vertcat(v, a, (z - bz) / hg))
    s_next = s
    for bj, kj in zip(a_tab[-1], ks):  # stiffly accurate: b = last row of A
        s_next = s_next + h * bj * kj
    return s_next


def _jacobians(expr: ca.SX, x: ca.SX) -> tuple[ca.SX, ca.SX]:
    """``d expr / dx`` by forward and by reverse mode (SX, the same values)."""
    eye = ca.SX.eye(x.numel())
    return ca.jtimes(expr, x, eye), ca.jtimes(expr, x, eye, True).T


def cheapest(candidates: list[ca.Function]) -> ca.Function:
    """The candidate (equal functions, written differently) with the fewest SX instructions.

    Which form gives the shorter code depends on the controller: reverse mode is 8 %
    shorter for B impedance_force's Newton function, forward mode 15 % shorter for
    B admittance's (BENCHMARKS.md, "Where the step's time goes"); the loop's residual
    likewise (:func:`contirobot_casadi.loop.build_loop`).
    """
    return min(candidates, key=lambda f: f.n_instructions())


def householder_inverse(a: ca.SX) -> ca.SX:
    """The inverse of a square SX matrix by Householder QR, as straight-line SX.

    ``A = Q R`` by ``n - 1`` reflections (each with the sign that avoids
    cancellation), then ``R X = Q^T`` by back substitution.  Backward stable
    like any Householder QR, without pivoting (none is possible in
    straight-line code), i.e. CasADi's run-time ``qr`` solver written out.
    Structural zeros of ``A`` are skipped (a column already zero below the
    diagonal needs no reflection), so a sparse Newton matrix costs less.

    Parameters
    ----------
    a : casadi.SX, shape (n, n)

    Returns
    -------
    casadi.SX, shape (n, n)
        ``A^-1``; inf or NaN entries if ``A`` is singular.
    """
    n = a.size1()
    if a.size2() != n:
        raise ValueError(f"householder_inverse needs a square matrix, got {a.size1()}x{a.size2()}")
    r = [[a[i, j] for j in range(n)] for i in range(n)]
    qt = [[ca.SX(1.0 if i == j else 0.0) for j in range(n)] for i in range(n)]
    for k in range(n - 1):
        x = [r[i][k] for i in range(k, n)]
        if all(xi.is_zero() for xi in x[1:]):
            continue
        norm = ca.sqrt(sum(xi * xi for xi in x))
        alpha = -ca.if_else(x[0] >= 0, 1.0, -1.0) * norm  # |x0 - alpha| >= |x0|
        v = [x[0] - alpha] + x[1:]
        beta = 2.0 / sum(vi * vi for vi in v)
        for rows, j0 in ((r, k + 1), (qt, 0)):
            for j in range(j0, n):
                col = [rows[i][j] for i in range(k, n)]
                if all(ci.is_zero() for ci in col):
                    continue
                d = beta * sum(vi * ci for vi, ci in zip(v, col))
                for i in range(k, n):
                    rows[i][j] = rows[i][j] - d * v[i - k]
        r[k][k] = alpha
        for i in range(k + 1, n):
            r[i][k] = ca.SX(0.0)
    x_cols = [[ca.SX(0.0)] * n for _ in range(n)]
    for j in range(n):
        for i in reversed(range(n)):
            acc = qt[i][j]
            for m in range(i + 1, n):
                acc = acc - r[i][m] * x_cols[m][j]
            x_cols[i][j] = acc / r[i][i]
    return ca.vertcat(*[ca.horzcat(*row) for row in x_cols])


def multistep(step: ca.Function, n_steps: int, name: str = "multistep") -> ca.Function:
    """``n_steps`` steps of ``step`` in one function (a loop in the generated C).

    Returns ``(ts, u, P, h) -> ts_next`` after ``n_steps`` steps.
    """
    if isinstance(n_steps, bool) or not isinstance(n_steps, int) or n_steps < 1:
        raise ValueError(f"n_steps must be an integer >= 1, got {n_steps!r}")
    if n_steps == 1:
        return step
    ts, u, prm, h = (ca.MX.sym(step.name_in(i), step.sparsity_in(i)) for i in range(4))
    folded = step.fold(n_steps)
    out = folded(ts, ca.repmat(u, 1, n_steps), ca.repmat(prm, 1, n_steps),
                 ca.repmat(h, 1, n_steps))
    return ca.Function(name, [ts, u, prm, h], [out], ["ts", "u", "P", "h"], ["ts_next"])


def stability_limit_rk4(lam_max: float) -> float:
    """Largest stable RK4 step [s] for the fastest real eigenvalue ``-lam_max`` [1/s]."""
    return 2.785293563405282 / abs(lam_max) if lam_max else math.inf
