"""The paper's six scenarios across two OS processes on udp_multicast, lockstep, seed 1.

These are the issue's quality bars: stopping distance within 1.5 % of the oracle, wheel lock
<= 1 %, v_x RMS error and theta settle time within their bounds.
"""

from __future__ import annotations

import pytest
from cli_helpers import sil

VX_RMS_MAX = {
    "high_mu": 0.1,
    "inclination": 0.1,
    "sigma0_plus20": 0.1,
    "low_mu": 0.25,
    "mu_jump_down": 0.25,
    "mu_jump_up": 0.25,
}


@pytest.mark.slow
@pytest.mark.parametrize("scenario", list(VX_RMS_MAX))
def test_ukf_meets_the_quality_bars(tmp_path, udp_port, scenario):
    ukf = sil(tmp_path / "ukf", udp_port, "--scenario", scenario, "--strategy", "ukf")
    oracle = sil(tmp_path / "oracle", udp_port + 1, "--scenario", scenario, "--strategy", "oracle")
    for s in (ukf, oracle):
        assert s["interface"] == "udp_multicast" and s["mode"] == "lockstep" and s["seed"] == 1
        assert s["missing"] == 0 and s["fallback_cycles"] == 0
    assert ukf["strategy"] == "ukf" and oracle["strategy"] == "oracle"
    ratio = ukf["stopping_distance_m"] / oracle["stopping_distance_m"]
    assert abs(ratio - 1) <= 0.015, (ukf["stopping_distance_m"], oracle["stopping_distance_m"])
    assert ukf["lock_fraction"] <= 0.01
    assert ukf["vx_error_rms_mps"] <= VX_RMS_MAX[scenario]
    assert ukf["theta_settle_s"] is not None and ukf["theta_settle_s"] <= 0.25
    if scenario.startswith("mu_jump"):
        assert ukf["theta_settle_after_jump_s"] is not None
        assert ukf["theta_settle_after_jump_s"] <= 0.15
    else:
        assert ukf["theta_settle_after_jump_s"] is None
