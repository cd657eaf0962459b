"""calibration/calibrate_driveline.py: tyre stiffness and damping from shift data."""

import numpy as np
import pytest

from calibration import calibrate_driveline as cal


# About 3 min (forward-mode Jacobian compile, ~10 Levenberg-Marquardt steps): slow set.
@pytest.mark.slow
def test_synthetic_twin_recovers_the_tyre_stiffness_and_damping():
    """A twin measurement (factors 1.25, 0.7, with 2 N m and 0.05 rad/s of noise) is fitted from
    (1, 1): the factors come back within 1 % and within 4 standard errors, and the weighted RMS
    residual is that of the noise (~1)."""
    result = cal.fit(cal.synthetic_measurement(seed=1))
    print(result)
    f, e = np.array(result["factors"]), np.array(result["factor_std_errors"])
    truth = np.array(cal.SYNTHETIC_TRUTH)
    assert np.all(np.abs(f - truth) <= 0.01 * truth)
    assert np.all(np.abs(f - truth) <= 4 * e)
    assert 0.9 < result["weighted_rms_residual"] < 1.1


def test_bad_noise_level_and_missing_columns_are_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="torque_sigma must be a finite value > 0"):
        cal.fit({}, torque_sigma=0.0)
    path = tmp_path / "m.csv"
    path.write_text("t_s,engine_speed_radps\n0,300\n1,250\n")
    with pytest.raises(ValueError, match="missing columns \\['output_torque_Nm'\\]"):
        cal.read_measurement(path)
