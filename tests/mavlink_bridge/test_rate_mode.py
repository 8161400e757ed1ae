"""Rate mode (issue 6): body-rate + thrust setpoints through the plant node's autopilot-style
rate loop converge on the paper scenario (robust variant, estimates 30 % high)."""
import subprocess
import sys

import pytest

from mavlink_bridge.cosim import run_cosim
from run_core.scenario import load_scenario


@pytest.mark.slow
def test_rate_mode_converges_through_the_plant_nodes_rate_loop(tmp_path):
    s = run_cosim(load_scenario("robust"), tmp_path, transport="memory", controller_mode="rate")
    assert s["controller_mode"] == "rate" and not s["diverged"] and s["rejected_messages"] == 0
    assert s["final_image_error_px"] < 1.0 and s["time_to_1px_s"] < 60.0
    assert s["max_abs_height_error_m"] < 0.5


def test_direct_transport_refuses_rate_mode_with_a_reason():
    r = subprocess.run([sys.executable, "-m", "helivs", "run", "--transport", "direct",
                        "--controller-mode", "rate", "--duration", "0.1"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "rate mode needs" in r.stderr
