"""Performance metrics of a closed-loop run (the metrics the paper's comparison needs).

Undefined metrics are ``None`` (``null`` in JSON), never a made-up number:
without a desired force (experiment A) there is no overshoot, settling time or
steady-state force error.
"""

from __future__ import annotations

import numpy as np

#: The settling band, relative to the target force.
SETTLING_BAND = 0.02


def settling_time(t: np.ndarray, y: np.ndarray, target: float, band: float = SETTLING_BAND
                  ) -> float | None:
    """First time after which ``y`` stays within ``band * |target|`` of ``target``.

    ``None`` if it is outside the band at the last sample (it never settled).
    """
    outside = np.abs(y - target) > band * abs(target)
    if outside[-1]:
        return None
    if not outside.any():
        return float(t[0])
    last = int(np.flatnonzero(outside)[-1])
    return float(t[last + 1])


def overshoot_pct(y: np.ndarray, target: float) -> float:
    """``100 (max y - target) / target``, 0 if ``y`` never exceeds the target."""
    return float(max(0.0, 100.0 * (np.max(y) - target) / target))


def rms(v: np.ndarray) -> float:
    """Root mean square over time of the Euclidean norm of the rows of ``v``."""
    return _rms_of_squares(np.sum(v * v, axis=1))


def _rms_of_squares(r2: np.ndarray) -> float:
    """:func:`rms` from the rows' squared norms ``r2`` (N,): ``np.mean``'s own arithmetic
    (one pairwise sum, divided by N), without its call overhead."""
    return float(np.sqrt(np.add.reduce(r2) / r2.size)) if r2.size else float("nan")


def compute_metrics(res, exp) -> dict:  # noqa: ANN001 - SimResult, Experiment
    """Metrics of ``res`` for experiment ``exp``.

    Keys: ``peak_force_N``, ``final_force_N`` (on ``exp.force_component``),
    ``overshoot_pct`` and ``settling_time_s`` (2 % band) and ``ss_force_error_N``
    (``F_d - F_final``) when there is a desired force; ``ss_position_error_m``
    (B: contact-component position minus ``x_e + F_d/k_e``; A: final
    ``|x - x_d|``); ``rms_path_error_m`` (RMS of ``|x - x_d|`` over the run, and
    per phase); ``first_contact_s`` (first sample with any wall force > 0);
    ``contact_spike_N`` (:func:`contact_spike`); with tendon actuation
    ``peak_tension_N`` and ``time_saturated_s`` (:func:`tension_metrics`).
    """
    t, c, f_ext = res.t, exp.force_component, res.f_ext
    f = f_ext[:, c]
    err = res.x - res.x_d
    # Each sample's squared error, once: the run's RMS and every phase's read it (a row's
    # sum does not depend on the other rows: the values rms(err[sel]) sums).
    err2 = np.sum(err * err, axis=1)
    peak = float(f.max())
    m: dict = {"peak_force_N": peak, "final_force_N": float(f[-1])}
    target = exp.force_target
    if target is not None:
        m["overshoot_pct"] = overshoot_pct(f, target)
        m["settling_time_s"] = settling_time(t, f, target)
        m["ss_force_error_N"] = float(target - f[-1])
        wall = next(w for w in exp.walls if w.component == c)
        x_goal = wall.position_at(t[-1]) + target / wall.stiffness
        m["ss_position_error_m"] = float(res.x[-1, c] - x_goal)
    else:
        m["overshoot_pct"] = None
        m["settling_time_s"] = None
        m["ss_force_error_N"] = None
        m["ss_position_error_m"] = float(np.linalg.norm(err[-1]))
    m["rms_path_error_m"] = _rms_of_squares(err2)
    edges = [t[0], *exp.phases, t[-1] + 1e-9]
    if exp.phases:
        for k, (a, b) in enumerate(zip(edges[:-1], edges[1:])):
            sel = (t >= a) & (t < b)
            m[f"rms_path_error_phase{k + 1}_m"] = _rms_of_squares(err2[sel])
    first = len(t)  # the first sample with a wall force > 0, of any wall
    for w in exp.walls:
        col = f_ext[:, w.component]
        m[f"peak_force_component{w.component}_N"] = peak if w.component == c else \
            float(col.max())
        first = min(first, _first_true(col > 0, first))
    m["first_contact_s"] = float(t[first]) if first < len(t) else None
    m["contact_spike_N"] = contact_spike(t, f)
    if getattr(res, "tensions", None) is not None:
        m.update(tension_metrics(res))
    return m


def _first_true(mask: np.ndarray, default: int) -> int:
    """The index of the first True of ``mask`` (1-D), else ``default``."""
    i = int(mask.argmax()) if mask.size else 0  # (argmax of booleans: the first True)
    return i if mask.size and mask[i] else default


#: Relative mismatch ``|tau - tau_c| / max(|tau_c|, TAU_FLOOR)`` above which the
#: tensions did not realise the command (a bound clipped them): far above the
#: allocation's round-off (1e-15), far below any saturation that matters.
SATURATION_TOLERANCE = 1e-9
#: Smallest command scale [N m] the mismatch is measured against.
TAU_FLOOR = 1e-9


def saturated(res) -> np.ndarray:  # noqa: ANN001 - SimResult
    """Per sample (N,): some tendon at ``f_max``, or the tensions not realising the command.

    ``f_max`` is ``res.meta["f_max"]`` (None entries: no limit).  A tendon held at
    ``f_min`` by the pretension lift is not saturated; one clipped to ``f_min``
    (the command would need it lower) is, because then ``tau != tau_c``.
    """
    f, tau, tau_c = res.tensions, res.tau, res.tau_command
    f_max = np.array([np.inf if v is None else v for v in
                      res.meta.get("f_max") or [None] * f.shape[1]], dtype=float)
    finite = np.isfinite(f_max)
    bound = np.where(finite, f_max, 0.0)  # no inf - inf below
    limit = np.where(finite, bound - 1e-12 * np.maximum(1.0, np.abs(bound)), np.inf)
    at_max = np.any(f >= limit, axis=1)
    scale = np.maximum(np.max(np.abs(tau_c), axis=1), TAU_FLOOR)
    missed = np.max(np.abs(tau - tau_c), axis=1) > SATURATION_TOLERANCE * scale
    return at_max | missed


def tension_metrics(res) -> dict:  # noqa: ANN001 - SimResult
    """``peak_tension_N`` (the largest logged tension) and ``time_saturated_s``.

    The time saturated is the summed length of the log intervals ending in a
    :func:`saturated` sample (resolution: the log interval).
    """
    sat = saturated(res)
    return {"peak_tension_N": float(np.max(res.tensions)),
            "time_saturated_s": float(np.sum(np.diff(res.t)[sat[1:]]))}


#: Window after the first contact in which a force spike is looked for [s].
SPIKE_WINDOW = 1.0


def contact_spike(t: np.ndarray, f: np.ndarray, window: float = SPIKE_WINDOW) -> float | None:
    """How far the force rises above where it is ``window`` s after first contact [N].

    ``max(F on [t_c, t_c + window]) - F(t_c + window)``, ``t_c`` the first
    sample with ``F > 0``; 0 for a force that only grows, ``None`` without contact.
    """
    i0 = _first_true(f > 0, -1)
    if i0 < 0:
        return None
    i1 = int(np.searchsorted(t, t[i0] + window))
    if i1 >= len(t):
        return None
    return float(max(0.0, np.max(f[i0:i1 + 1]) - f[i1]))
