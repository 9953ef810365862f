import numpy as np
import pytest

from contirobot_casadi.metrics import contact_spike, overshoot_pct, rms, settling_time


def test_settling_time_of_a_first_order_step():
    # y = 1 - exp(-t/tau) enters the 2 % band at t = tau ln 50.
    t = np.linspace(0, 10, 100001)
    y = 1 - np.exp(-t / 0.5)
    assert settling_time(t, y, 1.0) == pytest.approx(0.5 * np.log(50), abs=1e-4)
    assert overshoot_pct(y, 1.0) == 0.0
    assert settling_time(t, 0.5 * y, 1.0) is None  # never gets there


def test_overshoot_of_an_underdamped_step():
    # Second-order step, zeta = 0.5: overshoot 100 exp(-pi zeta / sqrt(1 - zeta^2)) = 16.3 %.
    zeta, wn = 0.5, 4.0
    t = np.linspace(0, 10, 200001)
    wd = wn * np.sqrt(1 - zeta ** 2)
    y = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta ** 2)
                                      * np.sin(wd * t))
    assert overshoot_pct(2 * y, 2.0) == pytest.approx(
        100 * np.exp(-np.pi * zeta / np.sqrt(1 - zeta ** 2)), rel=1e-4)


def test_rms_and_spike():
    assert rms(np.array([[3.0, 4.0], [3.0, 4.0]])) == 5.0
    t = np.linspace(0, 3, 301)
    f = np.where(t < 1, 0.0, 0.5)
    f[110] = 2.0  # a spike 0.1 s after contact
    assert contact_spike(t, f) == pytest.approx(1.5)
    assert contact_spike(t, np.zeros_like(t)) is None
    assert contact_spike(t, np.where(t < 1, 0.0, t - 1)) == 0.0


def test_compute_metrics_of_a_result_built_by_hand():
    # Two walls (components 0 and 3) touched at 0.3 s and 0.5 s; a path error of 5 m (a 3-4-0
    # triangle) before the phase edge at 1 s and 1 m after it: every metric is known by hand.
    from types import SimpleNamespace

    from contirobot_casadi.environment import Wall
    from contirobot_casadi.metrics import compute_metrics

    t = np.round(np.arange(0, 201) * 0.01, 12)  # 0 .. 2 s
    n = t.size
    x, x_d = np.zeros((n, 6)), np.zeros((n, 6))
    x[t < 1, 0], x[t < 1, 1] = 3.0, 4.0
    x[t >= 1, 5] = -1.0
    f_ext = np.zeros((n, 6))
    f_ext[t >= 0.5, 3] = 0.5
    f_ext[t == 0.6, 3] = 0.8  # a spike 0.1 s after its contact
    f_ext[t >= 0.3, 0] = 0.2
    res = SimpleNamespace(t=t, x=x, x_d=x_d, f_ext=f_ext, tensions=None)
    walls = (Wall(component=0, positions=(0.0,)), Wall(component=3, positions=(0.0,)))
    exp = SimpleNamespace(force_component=3, force_target=None, walls=walls, phases=(1.0,))
    m = compute_metrics(res, exp)
    assert m["peak_force_N"] == 0.8 and m["final_force_N"] == 0.5
    assert m["peak_force_component0_N"] == 0.2 and m["peak_force_component3_N"] == 0.8
    assert m["first_contact_s"] == 0.3  # the earlier wall's
    assert m["contact_spike_N"] == pytest.approx(0.3)  # on the force component's own wall
    assert m["rms_path_error_phase1_m"] == pytest.approx(5.0, rel=1e-15)
    assert m["rms_path_error_phase2_m"] == pytest.approx(1.0, rel=1e-15)
    assert m["rms_path_error_m"] == pytest.approx(np.sqrt((100 * 25 + 101 * 1) / 201), rel=1e-15)
    assert m["ss_position_error_m"] == 1.0 and m["overshoot_pct"] is None
    # no force on any wall: no contact, no spike
    m = compute_metrics(SimpleNamespace(t=t, x=x, x_d=x_d, f_ext=0 * f_ext, tensions=None), exp)
    assert m["first_contact_s"] is None and m["contact_spike_N"] is None
