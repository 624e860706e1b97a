"""The Go2 driver: LowState in, LowCmd out, wire-compatible with the robot's own SDK.

Every LowState's CRC is checked; bad frames are dropped and counted, never used. Every LowCmd carries
head FE EF, level_flag 0xFF, mode 0x01 on the 12 leg motors, PosStopF/VelStopF with zero gains on the
unused motor slots, and its CRC. Reads never block: the DDS receive thread (CycloneDDS's own, outside
Python) queues frames in the reader, and :meth:`Go2Driver.read` takes the newest valid one.

While active, the driver watches the link itself and :meth:`Go2Driver.fault` says what it found (the control
loop damps on it): another process commanding the motors, a LowState stream whose tick stopped or went back, and,
on the wall clock, a control thread that stopped writing (then the driver's own watchdog thread damps).
"""

from __future__ import annotations

import threading
import time
from collections import Counter

import numpy as np

from masq_deploy.config import RobotConfig
from masq_deploy.drivers.base import NUM_JOINTS, Driver, JointCommand, LifecycleState, RobotState
from masq_deploy.drivers.go2 import compiled
from masq_deploy.drivers.go2.codec import FrameFilter, LowCmdBuffer, LowStateBuffer
from masq_deploy.drivers.go2.fastpath import CommandScatter, StateGather
from masq_deploy.drivers.go2.transport import DdsTransport, Transport
from masq_deploy.errors import DriverError, DriverTimeoutError

#: Motor mode that enables a leg motor's PD loop.
MODE_FOC = 0x01
#: Valid LowStates in a row whose tick does not advance past the newest one before a frozen stream is reported.
#: The robot's tick is its ms clock and advances with every frame (2 ms at 500 Hz): 10 frames are 20 ms of a
#: robot clock that stood still, and a frame or two that DDS hands over late or twice do not count.
STALE_TICK_FRAMES = 10
#: How often the watchdog thread looks at the time of the last write before it trips (s).
WATCHDOG_CHECK_S = 0.005
#: How long a deactivation or shutdown waits for the watchdog thread to end (s).
WATCHDOG_JOIN_S = 1.0
_TICK_WRAP = 1 << 32


#: The driver's watchdog: a control thread silent this long (s) is hung, and the driver damps by itself.
DEFAULT_WATCHDOG_S = 0.05


def _lowcmd_buffer() -> LowCmdBuffer:
    """A LowCmd with the low-level header, the 12 leg motors in FOC mode and every other slot stopped."""
    tx = LowCmdBuffer()
    tx.set_low_level_header()
    tx.set_motors_stopped()
    tx.mode[:] = 0
    tx.mode[:NUM_JOINTS] = MODE_FOC
    return tx


def _fill(tx: LowCmdBuffer, cmd: JointCommand) -> None:
    """Put ``cmd`` into the leg motors' slots of ``tx``."""
    tx.q[:NUM_JOINTS] = cmd.q
    tx.dq[:NUM_JOINTS] = cmd.dq
    tx.kp[:NUM_JOINTS] = cmd.kp
    tx.kd[:NUM_JOINTS] = cmd.kd
    tx.tau[:NUM_JOINTS] = cmd.tau


def tick_advances(new: int, ref: int) -> bool:
    """Whether the u32 ms tick ``new`` is after ``ref`` (modulo its wrap, 49.7 days)."""
    return 0 < (new - ref) % _TICK_WRAP < _TICK_WRAP // 2


class Go2Driver(Driver):
    """A Unitree Go2 over DDS (or anything that speaks its topics, such as ``masq-deploy sim``).

    Args:
        robot: The robot config (joint names, limits, gains, DDS defaults).
        interface: Network interface; defaults to the config's ``dds.interface``.
        domain: DDS domain id; defaults to the config's ``dds.domain``.
        transport: The network seam; a :class:`DdsTransport` on ``interface``/``domain`` when None.
        release_sport_mode: Release sport mode through motion_switcher in :meth:`activate`.
        clock: Time source (s) used to stamp states: the loop's clock (a simulated one in lockstep). The wait for
            the first state in :meth:`configure` is always on the wall clock.
        watchdog_s: The driver's own watchdog (s of wall time; 0 turns it off; None: 50 ms, or the config's state
            timeout when that is longer, since a config that lets the state be that old lets the loop be that
            late). While active, a daemon thread looks
            at the time of the last :meth:`write` every few ms; once that is older than this, it latches
            (:meth:`fault` says so), publishes damping LowCmds from a buffer of its own at the command rate until
            deactivation, and every later :meth:`write` sends damping whatever it is given: a control thread that
            hung while a stiff command was the last one out does not leave the robot holding it. Only on a transport
            on the wall clock (``transport.wall_clock``): on simulated time the fake robot does not advance while
            the controller is silent, so there is nothing to catch, and the watchdog is off. It needs the
            interpreter: a control thread stuck in a C call that holds the GIL, or a long garbage collection, stops
            it too.
    """

    name = "go2"

    def __init__(
        self,
        robot: RobotConfig,
        *,
        interface: str | None = None,
        domain: int | None = None,
        transport: Transport | None = None,
        release_sport_mode: bool = True,
        clock=time.monotonic,
        watchdog_s: float | None = None,
    ) -> None:
        super().__init__()
        self.robot = robot
        self.joint_names = tuple(robot.robot.joint_names)
        dds = robot.dds
        self.interface = interface or dds.interface
        self.domain = dds.domain if domain is None else domain
        self.transport = transport or DdsTransport(
            interface=self.interface,
            domain=self.domain,
            lowstate_topic=dds.lowstate_topic,
            lowcmd_topic=dds.lowcmd_topic,
            motion_switcher=dds.motion_switcher_service,
            rpc_timeout_s=dds.rpc_timeout_s,
        )
        self.release_sport_mode = release_sport_mode
        self.clock = clock
        #: Counts: states received/valid, crc_errors, frame_errors, commands sent.
        self.stats: Counter[str] = Counter()
        #: Sport modes released by activate(), for the run log.
        self.released_modes: list[str] = []
        self._filter = FrameFilter(
            LowStateBuffer, self.stats, ("states_received", "frame_errors", "crc_errors", "states_valid")
        )
        # The newest valid frame becomes the state in a few gathers (reserve[0] is read as the motor's error word).
        self._gather = StateGather(self._filter.latest)
        self._state = RobotState()
        self._tx = _lowcmd_buffer()
        self._tau_max = np.array(robot.joints.tau_max, dtype=np.float64)
        self._scatter = CommandScatter(self._tx, self._tau_max)
        self._sent = JointCommand()
        #: Which wire codec this driver's buffers use, in words (compiled, or pure Python and why).
        self.wire_codec = compiled.describe()
        #: CRC of the last LowCmd published (it identifies the frame on the wire); 0 before the first.
        self.last_crc = 0
        if watchdog_s is None:
            watchdog_s = max(DEFAULT_WATCHDOG_S, robot.safety.state_timeout_s)
        if not watchdog_s >= 0:
            raise DriverError(f"watchdog_s {watchdog_s!r}: expected seconds >= 0 (0 turns the watchdog off)")
        self.watchdog_s = float(watchdog_s)
        self.command_period = 1.0 / robot.rates.command_hz
        #: What :meth:`fault` reports: the first fault found while active; None while all is well.
        self._fault: str | None = None
        self._take_foreign = None
        #: The newest valid LowState tick and how many valid frames in a row did not advance past it.
        self._tick_ref: int | None = None
        self._stale = 0
        self._stale_from: int | None = None
        # The watchdog: the wall time of the last write (the control thread's only part: one float store), the
        # latch, its thread, and a damping frame of its own, encoded once.
        self._last_write = 0.0
        self._watchdog_tripped = False
        self._watchdog: threading.Thread | None = None
        self._watchdog_stop = threading.Event()
        #: Damping frames the watchdog thread published, and its writes that failed.
        self.watchdog_frames = 0
        self.watchdog_write_errors = 0
        self._damp = JointCommand.damping(robot.gains.damping_kd)
        wd = _lowcmd_buffer()
        _fill(wd, self._damp)
        self._watchdog_frame = bytes(wd.encode())
        #: CRC of the watchdog's damping frame (it names the frame on the wire).
        self.watchdog_crc = int(wd.crc)

    # ---- lifecycle hooks --------------------------------------------------------------------------
    def _on_configure(self) -> None:
        self.transport.open()
        timeout = self.robot.dds.state_timeout_s
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self._poll()
            if self._state.seq:
                return
            time.sleep(0.001)
        bad = f"; {self.stats['crc_errors']} frames with a bad CRC were dropped" if self.stats["crc_errors"] else ""
        raise DriverTimeoutError(
            f"no valid LowState within {timeout:.1f} s on {self.transport.description}{bad}. Usual causes: the robot "
            "is off or on another network interface (--iface), the domain id differs (--domain; the robot uses 0), "
            "the Ethernet cable, or a simulator that is not running"
        )

    def _on_activate(self) -> None:
        # Listen long enough to hear any publisher at 50 Hz or faster.
        others = self.transport.foreign_lowcmds(window_s=0.1)
        if others:
            raise DriverError(
                f"another process already publishes {self.robot.dds.lowcmd_topic} on {self.transport.description} "
                f"({others} commands in 0.1 s): stop it before taking control of the motors"
            )
        if self.release_sport_mode:
            self.released_modes = self.transport.release_sport_mode(timeout_s=10.0)
        self._fault = None
        self._stale, self._stale_from = 0, None
        self._watchdog_tripped = False
        # From here every read also takes what other processes published on the command topic since the window.
        self._take_foreign = getattr(self.transport, "take_foreign_lowcmds", None)
        self._poll()
        # The first command holds nothing: zero stiffness at the measured pose.
        self._write(JointCommand.damping(self.robot.gains.passive_kd))
        if self.watchdog_s > 0 and getattr(self.transport, "wall_clock", False):
            self._start_watchdog()

    def _on_deactivate(self) -> None:
        self._stop_watchdog()
        self._take_foreign = None
        self._poll()
        step = getattr(self.transport, "next_instant", None)
        for _ in range(3):
            if step is not None:
                # On simulated time each frame answers an instant of its own, after the one the loop's last command
                # answered: the fake robot acts on all three, whatever the host's timing.
                step()
            self._write(self._damp)

    def _on_shutdown(self) -> None:
        self._stop_watchdog()
        self.transport.close()

    # ---- faults the driver finds itself ----------------------------------------------------------------
    def fault(self) -> str | None:
        """The first fault found while active, or None: another process publishing LowCmd (named as DDS discovery
        knows it), a LowState tick that stopped advancing or went back, or the watchdog's trip. Checked on every
        read; this only returns what was found."""
        return self._fault

    def _report(self, message: str) -> None:
        if self._fault is None:
            self._fault = message

    def _check_foreign(self, handles: list[int]) -> None:
        self.stats["foreign_lowcmds"] += len(handles)
        if self._fault is not None:
            return
        try:
            who = self.transport.describe_lowcmd_publisher(handles[-1])
        except Exception as exc:  # naming it is a courtesy: the fault stands without a name
            who = f"not named: {type(exc).__name__}: {exc}"
        self._report(
            f"another process publishes {self.robot.dds.lowcmd_topic} ({who}): two commanders fight over the "
            f"motors; {len(handles)} of its commands arrived since the last read"
        )

    def _check_tick(self, tick: int) -> None:
        ref = self._tick_ref
        if ref is None or tick_advances(tick, ref):
            self._tick_ref, self._stale, self._stale_from = tick, 0, None
            return
        if self.lifecycle is not LifecycleState.ACTIVE:
            # Before activation a fake robot on simulated time publishes its first instant again and again.
            return
        if self._stale == 0:
            self._stale_from = ref
        self._stale += 1
        if self._stale >= STALE_TICK_FRAMES:
            what = (f"stopped at {tick} ms" if tick == self._stale_from
                    else f"went back from {self._stale_from} to {tick} ms")
            self._report(
                f"the LowState tick {what}: {self._stale} valid frames in a row did not advance the robot's clock "
                "(a frozen or replayed state stream)"
            )

    # ---- the watchdog -------------------------------------------------------------------------------
    def _start_watchdog(self) -> None:
        self._watchdog_stop.clear()
        self._watchdog = threading.Thread(target=self._watch, name="go2-watchdog", daemon=True)
        self._watchdog.start()

    def _stop_watchdog(self) -> None:
        thread, self._watchdog = self._watchdog, None
        if thread is not None:
            self._watchdog_stop.set()
            thread.join(WATCHDOG_JOIN_S)
            if thread.is_alive():
                self.stats["watchdog_join_timeouts"] += 1
        if self.watchdog_frames or self.watchdog_write_errors:
            self.stats["watchdog_frames"] = self.watchdog_frames
            self.stats["watchdog_write_errors"] = self.watchdog_write_errors

    def _watch(self) -> None:
        # On absolute deadlines, so the damping frames keep the command rate however late each wake-up is.
        due = time.monotonic() + WATCHDOG_CHECK_S
        while not self._watchdog_stop.wait(max(0.0, due - time.monotonic())):
            now = time.monotonic()
            due = max(due, now - self.command_period) + self._watch_once(now)

    def _watch_once(self, now: float) -> float:
        """One look of the watchdog at wall time ``now`` (monotonic s): trip once the last write is older than
        :attr:`watchdog_s`, and once tripped, publish its damping frame. Returns how long to wait before the next
        look: a few ms while all is well, a command period once tripped."""
        if not self._watchdog_tripped:
            silent = now - self._last_write
            if silent <= self.watchdog_s:
                return WATCHDOG_CHECK_S
            self._watchdog_tripped = True
            self._report(
                f"the control thread sent nothing for {silent * 1e3:.0f} ms (limit {self.watchdog_s * 1e3:.0f} ms): "
                "the driver's watchdog damped"
            )
        try:
            self.transport.write_lowcmd(self._watchdog_frame)
        except Exception:  # the thread must outlive a failed write: the next period tries again
            self.watchdog_write_errors += 1
        else:
            self.watchdog_frames += 1
        return self.command_period

    # ---- I/O --------------------------------------------------------------------------------------
    def _poll(self) -> None:
        # Every frame is checked so each bad one is counted, and each valid one's tick is judged; only the newest
        # valid one becomes the state.
        valid = 0
        feed, tick = self._filter.feed, self._gather.tick
        for frame in self.transport.take_lowstate():
            if feed([frame]):
                valid += 1
                self._check_tick(tick())
        if valid:
            st = self._state
            self._gather.fill(st)
            # seq counts every valid frame, so a reader that sees it jump knows how many samples it did not see.
            st.seq += valid
            st.stamp = self.clock()
        if self._take_foreign is not None:
            handles = self._take_foreign()
            if handles:
                self._check_foreign(handles)

    def _read(self) -> RobotState:
        self._poll()
        return self._state

    def _write(self, cmd: JointCommand) -> JointCommand:
        if self._watchdog_tripped:
            # After a stall nothing stiff leaves: the caller's command is replaced by damping.
            cmd = self._damp
        sent = self._send(cmd)
        self._last_write = time.monotonic()
        if self._watchdog_tripped and cmd is not self._damp:
            # The watchdog tripped while this command was on its way out: damping goes out after it.
            sent = self._send(self._damp)
        return sent

    def _send(self, cmd: JointCommand) -> JointCommand:
        tx, sent = self._tx, self._sent
        if not self._scatter.send(cmd, sent):
            raise DriverError("refusing to send a LowCmd with NaN or Inf in it (the supervisor should have damped)")
        self.transport.write_lowcmd(tx.encode())
        self.last_crc = tx.stored_crc()
        self.stats["commands_sent"] += 1
        return sent
