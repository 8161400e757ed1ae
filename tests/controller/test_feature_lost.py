"""Feature lost from view (Measurement.pixel is None): hold, do not chase a stale pixel."""
import numpy as np
import pytest

from controller import make_controller
from controller.types import Measurement
from run_core.scenario import load_scenario


def meas(t, pixel, vel=(1.0, -0.5, 0.0)):
    return Measurement(t=t, pos_ned=np.array([10.0, -52.0, -55.0]), vel_ned=np.array(vel),
                       euler=np.array([0.02, -0.03, 0.01]), rates_body=np.zeros(3),
                       pixel=None if pixel is None else np.asarray(pixel, float))


@pytest.mark.parametrize("variant", ["paper", "paper-noadapt", "robust"])
def test_lost_feature_equals_zero_image_error(variant):
    cfg = load_scenario("paper", overrides={"controller": {"variant": variant}}).controller_cfg
    a, b = make_controller(cfg), make_controller(cfg)
    for k in range(5):      # a stale pixel far from y_d was seen first by both
        a.step(k * 0.002, meas(k * 0.002, (470.0, 200.0)))
        b.step(k * 0.002, meas(k * 0.002, (470.0, 200.0)))
    ca = a.step(0.01, meas(0.01, None))
    cb = b.step(0.01, meas(0.01, cfg.targets.y_d))
    assert a.feature_lost and not b.feature_lost
    if variant != "robust":
        assert ca.u == pytest.approx(cb.u, rel=1e-12)
        assert np.allclose(ca.tau, cb.tau, rtol=1e-9, atol=1e-12)
    else:   # robust de-rotates the pixel (y_d seen from a tilted camera is not "on target")
        assert np.allclose(a.diagnostics()["velocity_ref_ned"], 0.0)
    # and the command differs from chasing the stale pixel
    c = make_controller(cfg)
    for k in range(6):
        cc = c.step(k * 0.002, meas(k * 0.002, (470.0, 200.0)))
    assert not np.allclose(cc.tau, ca.tau)
