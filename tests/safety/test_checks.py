from __future__ import annotations

import pytest

from masq_deploy.config import load_robot_config
from masq_deploy.contract import PolicyContract, PolicySection
from masq_deploy.errors import SafetyError
from masq_deploy.safety.checks import check_contract


@pytest.mark.parametrize("dt", [0.02, 0.004, 0.002])
def test_a_policy_period_of_whole_command_ticks_is_accepted(dt: float) -> None:
    check_contract(PolicyContract(policy=PolicySection(dt=dt)), load_robot_config("go2"))


@pytest.mark.parametrize("dt", [0.0025, 0.021, 0.001])
def test_a_policy_period_off_the_command_ticks_is_refused_in_one_line(dt: float) -> None:
    # 1.25 and 10.5 ticks at 500 Hz, and half a tick (the loop could only step it once per tick)
    with pytest.raises(SafetyError, match=rf"^startup check: policy dt {dt} s is not a whole number of 500 Hz"):
        check_contract(PolicyContract(policy=PolicySection(dt=dt)), load_robot_config("go2"))
