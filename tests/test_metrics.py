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
