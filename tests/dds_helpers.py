"""Helpers for tests that talk DDS on loopback: free domain ids, a fake robot in its own process, and the Go2 driver
on that fake robot's simulated clock."""

from __future__ import annotations

from pathlib import Path

from masq_deploy.config import CONFIG_DIR, load_robot_config
from masq_deploy.drivers.go2.go2 import Go2Driver
from masq_deploy.drivers.go2.transport import configure_cyclonedds
from masq_deploy.drivers.mujoco_sim.process import SimProcess, claim_domain
from masq_deploy.drivers.mujoco_sim.sim_summary import SimSummary
from masq_deploy.drivers.mujoco_sim.simtime import SimClock, sim_time_driver

REPO_ROOT = Path(__file__).resolve().parent.parent

_GO2 = load_robot_config("go2")
#: The state watchdog's limit (s) for the few real-time tests (``@pytest.mark.realtime``) whose subject is not that
#: watchdog. Their host is a shared virtual machine whose hypervisor takes the CPU away for 5-20 ms at times (and
#: for 101 ms once in a CI run): that must not read as a lost robot in a test about walking. Tests on the fake
#: robot's simulated clock use the Go2's own 20 ms: there a host that stalls stops the clock for both sides. It is
#: the loader's upper bound for the value: a config cannot let the state age longer.
PATIENT_STATE_TIMEOUT_S = 0.1


def patient_config_file(directory: Path, state_timeout_s: float = PATIENT_STATE_TIMEOUT_S) -> Path:
    """The Go2's firmware config as a file in ``directory`` with its state watchdog at ``state_timeout_s``, for
    ``--robot`` on the command line of a real-time dry run (the run path and the fake robot both read it)."""
    text = (CONFIG_DIR / "go2.toml").read_text()
    line = f"state_timeout_s = {_GO2.safety.state_timeout_s:g}\n"
    start = text.index("\n[safety]\n")
    at = text.index(line, start)
    path = directory / "go2_patient.toml"
    path.write_text(text[:at] + f"state_timeout_s = {state_timeout_s:g}\n" + text[at + len(line):])
    assert load_robot_config(path).safety.state_timeout_s == state_timeout_s
    return path


def loopback_dds() -> None:
    """Bind this test process's CycloneDDS to loopback with unicast discovery."""
    configure_cyclonedds("lo")


#: The domain this test process holds now (see :func:`free_domain`).
_claim: list = []


def free_domain() -> int:
    """A DDS domain id that no other run on this host holds, claimed for this test (the one the previous test of
    this process claimed is let go: tests run one at a time).

    A fake robot on a domain that another one already serves would mix two clocks and two state streams: the host
    is shared with other test sessions, dry runs and benchmarks, which claim theirs the same way.
    """
    while _claim:
        _claim.pop().close()
    domain, lock = claim_domain()
    _claim.append(lock)
    return domain


def sim_time_go2(domain: int, *, release_sport_mode: bool = True) -> tuple[Go2Driver, SimClock]:
    """The Go2 driver on loopback on a fake robot's simulated clock, and that clock (as ``run_session`` builds them
    with ``RunOptions(clock="sim")``).

    Every LowCmd the driver writes answers the clock's current instant, and the fake robot steps only on an answer:
    a test that drives it by hand calls ``clock.sleep_until(clock.now())`` for the next instant (its LowState is
    then here), reads, and writes once per tick.
    """
    drv, clock = sim_time_driver(_GO2, interface="lo", domain=domain)
    drv.release_sport_mode = release_sport_mode
    return drv, clock


class FakeRobotProcess(SimProcess):
    """``masq-deploy sim`` in a separate process on loopback, started at once; stops by itself after ``duration`` s.

    Args:
        domain: DDS domain id.
        duration: Wall-clock seconds after which the fake robot exits on its own (a bound for every test).
        clock: "sim" (the default): it owns a simulated clock and steps once the controller answers each tick
            (lockstep), so nothing the host does shows; "wall": real time, for the ``realtime`` tests.
        extra: More command-line flags (after ``--clock``, so a ``--clock`` among them wins).
    """

    def __init__(self, domain: int, *, duration: float = 30.0, clock: str = "sim",
                 extra: list[str] | None = None) -> None:
        super().__init__(domain, args=[f"--clock={clock}", *(extra or [])], duration=duration, cwd=REPO_ROOT)
        self.start()

    @property
    def stats(self) -> SimSummary | None:
        """The fake robot's summary (counters and stall record) once stopped."""
        return self.summary

    def __enter__(self) -> FakeRobotProcess:
        return self
