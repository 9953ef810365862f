"""SimOptions: every option checked, one line naming it."""
import numpy as np
import pytest

from contirobot_casadi.allocation import TensionAllocation
from contirobot_casadi.options import SimOptions


def test_simoptions_accepts_numpy_numbers_and_bounds_newton_iterations():
    opt = SimOptions(dt=np.float32(1e-3), log_dt=np.float64(0.01), newton_iters=np.int64(3))
    # float32(1e-3) is 0.0010000000474974513: read as the decimal it stands for
    assert opt.dt == 0.001 and type(opt.dt) is float and type(opt.newton_iters) is int
    assert opt.ticks_per_log == 10
    with pytest.raises(ValueError, match="SimOptions.newton_iters must be a whole number"):
        SimOptions(newton_iters=21)
    with pytest.raises(ValueError, match="SimOptions.chunk must be a whole number >= 1, got 100.0"):
        SimOptions(chunk=100.0)
    with pytest.raises(ValueError, match="SimOptions.dt must be a number"):
        SimOptions(dt="1e-3")


def test_actuation_options_are_checked():
    with pytest.raises(ValueError, match="SimOptions.actuation must be one of"):
        SimOptions(actuation="cable")
    with pytest.raises(ValueError, match="need SimOptions.actuation = 'tendons'"):
        SimOptions(allocation=TensionAllocation(f_max=1.0))
    with pytest.raises(ValueError, match="SimOptions.allocation must be a TensionAllocation"):
        SimOptions(actuation="tendons", allocation={"f_max": 1.0})
    assert SimOptions().tension_allocation is None
    assert SimOptions(actuation="tendons").tension_allocation == TensionAllocation()


@pytest.mark.parametrize("value,msg", [
    (0, "SimOptions.newton_reuse must be a whole number >= 1, got 0"),
    (1.5, "SimOptions.newton_reuse must be a whole number >= 1, got 1.5"),
    (True, "SimOptions.newton_reuse must be a whole number >= 1, got True"),
])
def test_newton_reuse_bad_values(value, msg):
    with pytest.raises(ValueError, match=msg.replace("(", r"\(")):
        SimOptions(method="sdirk3_id", newton_reuse=value)


def test_adaptive_options_are_checked():
    for kw, name in ((dict(rtol=0.0), "rtol"), (dict(rtol=-1e-3), "rtol"),
                     (dict(rtol=float("nan")), "rtol"), (dict(atol=0.0), "atol"),
                     (dict(atol=float("inf")), "atol"), (dict(rtol=1.0), "rtol"),
                     (dict(h_max=0.0), "h_max"), (dict(control_rate=100.0), "control_rate")):
        with pytest.raises(ValueError, match=rf"SimOptions\.{name}") as exc:
            SimOptions(method="esdirk3", **kw)
        assert "\n" not in str(exc.value)
    # the log_dt multiple-of-dt rule is the fixed step's
    assert SimOptions(method="esdirk3", dt=3e-3, log_dt=0.01).log_dt == 0.01
    with pytest.raises(ValueError, match="multiple"):
        SimOptions(method="sdirk3", dt=3e-3, log_dt=0.01)


def test_samples_per_call_defaults_by_method():
    # A fixed step logs FIXED_CHUNK samples a call; the adaptive driver, which restarts its
    # Jacobian at every call, ADAPTIVE_CHUNK; an explicit chunk is kept with either.
    from contirobot_casadi.options import ADAPTIVE_CHUNK, FIXED_CHUNK

    assert SimOptions().samples_per_call == FIXED_CHUNK == 250
    assert SimOptions(method="esdirk3").samples_per_call == ADAPTIVE_CHUNK > FIXED_CHUNK
    assert SimOptions(chunk=7).samples_per_call == 7
    assert SimOptions(method="esdirk3", chunk=7).samples_per_call == 7
