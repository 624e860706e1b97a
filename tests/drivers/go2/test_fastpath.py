"""The driver's gather and scatter against the frames' named fields, on random records."""

import numpy as np
import pytest

from masq_deploy.drivers.base import JointCommand, RobotState
from masq_deploy.drivers.go2.codec import LowCmdBuffer, LowStateBuffer
from masq_deploy.drivers.go2.fastpath import CommandScatter, StateGather, element_index
from masq_deploy.telemetry.tap import TickSnapshot

pytestmark = pytest.mark.usefixtures("codec")


def _random_lowstate(seed: int) -> LowStateBuffer:
    rng = np.random.default_rng(seed)
    buf = LowStateBuffer()
    u8 = buf._record.view(np.uint8)
    u8[:] = rng.integers(0, 256, u8.size, dtype=np.uint8)
    # Finite floats everywhere a float lies, so equality is a fair test.
    for name in ("q", "dq", "ddq", "tau_est", "quaternion", "gyroscope", "accelerometer", "rpy"):
        view = getattr(buf, name)
        view[...] = rng.normal(size=view.shape)
    buf.power_v, buf.power_a = 28.5, -3.25
    return buf


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_gather_reads_every_field_the_named_views_hold(seed):
    frame = _random_lowstate(seed)
    st = RobotState()
    StateGather(frame).fill(st)
    motors = frame.c["motor_state"]
    np.testing.assert_array_equal(st.q, frame.q[:12])
    np.testing.assert_array_equal(st.dq, frame.dq[:12])
    np.testing.assert_array_equal(st.tau_est, frame.tau_est[:12])
    np.testing.assert_array_equal(st.quat, frame.quaternion)
    np.testing.assert_array_equal(st.gyro, frame.gyroscope)
    np.testing.assert_array_equal(st.acc, frame.accelerometer)
    np.testing.assert_array_equal(st.rpy, frame.rpy)
    np.testing.assert_array_equal(st.foot_force, frame.foot_force)
    np.testing.assert_array_equal(st.motor_temp, frame.temperature[:12])
    np.testing.assert_array_equal(st.motor_lost, motors["lost"][:12])
    np.testing.assert_array_equal(st.motor_error, motors["reserve"][:12, 0])
    np.testing.assert_array_equal(st.wireless_remote, frame.wireless_remote)
    assert st.battery_soc == float(frame.bms_soc)
    assert (st.power_v, st.power_a) == (28.5, -3.25)
    assert st.tick == frame.tick


def test_the_scatter_writes_the_leg_slots_and_nothing_else():
    rng = np.random.default_rng(5)
    frame = LowCmdBuffer()
    frame.set_low_level_header()
    frame.set_motors_stopped()
    before = frame.c_bytes()
    cmd = JointCommand(q=rng.normal(size=12), dq=rng.normal(size=12), kp=rng.uniform(0, 80, 12),
                       kd=rng.uniform(0, 3, 12), tau=rng.normal(size=12))
    CommandScatter(frame).put(cmd)
    for name in ("q", "dq", "kp", "kd", "tau"):
        np.testing.assert_array_equal(getattr(frame, name)[:12], getattr(cmd, name).astype(np.float32))
    expected = LowCmdBuffer()
    expected._record[...] = np.frombuffer(before, dtype=expected._record.dtype)
    for name in ("q", "dq", "kp", "kd", "tau"):
        getattr(expected, name)[:12] = getattr(cmd, name)
    assert frame.c_bytes() == expected.c_bytes()


def test_element_index_refuses_a_misaligned_field():
    rec = np.zeros(1, dtype=[("a", "u1"), ("b", "<f4")])
    with pytest.raises(ValueError, match="not 4-byte aligned"):
        element_index(rec, rec.reshape(())["b"], 4)


def test_state_fields_are_views_of_its_buffers_and_assignment_copies():
    st = RobotState(q=np.arange(12.0), foot_force=np.full(4, 7.0))
    q = st.q
    st.q = np.ones(12)
    assert st.q is q and (st.f[:12] == 1.0).all()
    st.battery_soc = 55.0
    assert st.battery_soc == 55.0 and 55.0 in st.f
    other = RobotState()
    other.copy_from(st)
    np.testing.assert_array_equal(other.f, st.f)
    with pytest.raises(TypeError, match="no field 'bogus'"):
        RobotState(bogus=1)


@pytest.mark.parametrize(("record", "name"), [(RobotState, "f"), (RobotState, "copy_from"), (JointCommand, "buf"),
                                              (TickSnapshot, "row"), (TickSnapshot, "tau_pred_x")])
def test_a_constructor_refuses_a_buffer_or_a_method_as_a_field(record, name):
    # Taken as a field, a buffer would be replaced under the views that point into it.
    with pytest.raises(TypeError, match=f"{record.__name__} has no field '{name}'"):
        record(**{name: np.zeros(3)})


def test_command_finiteness_and_damping_on_the_one_buffer():
    cmd = JointCommand(q=np.zeros(12), kp=np.full(12, 20.0))
    assert cmd.is_finite()
    cmd.tau[3] = np.inf
    assert not cmd.is_finite()
    cmd.set_damping(2.0)
    assert cmd.is_finite() and (cmd.kp == 0).all() and (cmd.kd == 2.0).all()
    assert JointCommand.damping(2.0) == cmd
