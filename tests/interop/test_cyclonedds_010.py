"""Interoperability with CycloneDDS 0.10.x, the robot's DDS: a C peer built from our IDL talks to our Python side.

The peer (``c_peer/peer.c``) is compiled here with the 0.10.x ``idlc`` and ``libddsc`` from
``masq_deploy/drivers/go2/idl``. It shares no code with the Python side: its types come from idlc, its CRC is
its own bitwise loop over the C structs, and its motion_switcher client is written against the wire types
only. What it exchanges with us is what a 0.10.x C/C++ program built from the robot's interface would.
"""

import json
import os
import queue
import resource
import shutil
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import cyclonedds.idl.annotations as annotate
import cyclonedds.idl.types as types
import numpy as np
import pytest
from cyclonedds.domain import DomainParticipant
from cyclonedds.idl import IdlStruct
from cyclonedds.idl._support import Endianness
from cyclonedds.idl._typesupport.DDS.XTypes import TypeInformation
from cyclonedds.pub import DataWriter
from cyclonedds.sub import DataReader
from cyclonedds.topic import Topic
from dds_helpers import REPO_ROOT, FakeRobotProcess, free_domain, loopback_dds

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.go2 import cdr_layout, msgs
from masq_deploy.drivers.go2.codec import LowCmdBuffer, LowStateBuffer, SportModeStateBuffer
from masq_deploy.drivers.go2.dds_config import cyclonedds_xml
from masq_deploy.drivers.go2.dds_raw import take_raw, write_raw
from masq_deploy.drivers.go2.go2 import Go2Driver
from masq_deploy.drivers.go2.msgs import LowCmd_, LowState_, SportModeState_
from masq_deploy.drivers.go2.rpc import READER_QOS, WRITER_QOS

IDL_DIR = REPO_ROOT / "masq_deploy" / "drivers" / "go2" / "idl"
PEER_SOURCE = Path(__file__).resolve().parent / "c_peer" / "peer.c"
DEFAULT_POSE = np.array([-0.1, 0.8, -1.5, 0.1, 0.8, -1.5, -0.1, 1.0, -1.5, 0.1, 1.0, -1.5])

pytestmark = pytest.mark.slow


# --------------------------------------------------------------------------------------------------
# Building and running the peer


def _run(cmd: list[str], **kwargs: object) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False, **kwargs)


def _require_toolchain(work: Path) -> tuple[str, str]:
    """Paths of idlc and gcc, after checking that the 0.10.x headers and library are there; skips otherwise."""
    idlc = shutil.which("idlc")
    if idlc is None:
        pytest.skip("idlc (the CycloneDDS IDL compiler) not found: install the Debian package cyclonedds-tools")
    gcc = shutil.which("gcc")
    if gcc is None:
        pytest.skip("gcc not found: install the Debian package gcc")
    libc_probe = work / "libc_probe.c"
    libc_probe.write_text("#include <stdio.h>\n#include <stdint.h>\n")
    if _run([gcc, "-E", str(libc_probe)]).returncode != 0:
        pytest.skip("the C library headers (stdio.h) are missing: install the Debian package libc6-dev")
    probe = work / "probe.c"
    probe.write_text("#include <dds/dds.h>\n#include <dds/version.h>\nDDS_VERSION\n")
    pre = _run([gcc, "-E", "-P", str(probe)])
    if pre.returncode != 0:
        why = next((line for line in pre.stderr.splitlines() if "error" in line), "gcc -E failed").strip()
        pytest.skip(f"CycloneDDS C headers (dds/dds.h) not found: install the Debian package cyclonedds-dev ({why})")
    header_version = pre.stdout.strip().splitlines()[-1].strip('"')
    if not header_version.startswith("0.10."):
        pytest.skip(f"this test is about CycloneDDS 0.10.x (the robot's version); the headers are {header_version}: "
                    "install the Debian package cyclonedds-dev 0.10.x")
    lib = _run([gcc, "-print-file-name=libddsc.so"]).stdout.strip()
    if not os.path.isabs(lib):
        pytest.skip("libddsc.so not found: install the Debian package cyclonedds-dev")
    idlc_version = _run([idlc, "-v"]).stdout.strip()
    if "0.10." not in idlc_version:
        pytest.skip(f"idlc is not the 0.10.x one ({idlc_version or 'no version'}): install the Debian package "
                    "cyclonedds-tools 0.10.x")
    return idlc, gcc


@pytest.fixture(scope="module")
def peer_exe(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Build the C peer once per module from our IDL with the 0.10.x idlc, gcc and libddsc."""
    work = tmp_path_factory.mktemp("c_peer")
    idlc, gcc = _require_toolchain(work)
    for idl in ("unitree_go.idl", "unitree_api.idl"):
        out = _run([idlc, "-l", "c", "-o", str(work), str(IDL_DIR / idl)])
        if out.returncode != 0:
            pytest.fail(f"idlc rejected {idl}:\n{out.stdout}{out.stderr}")
    exe = work / "peer"
    cmd = [gcc, "-std=gnu11", "-O2", "-Wall", "-Wextra", "-I", str(work), "-o", str(exe), str(PEER_SOURCE),
           str(work / "unitree_go.c"), str(work / "unitree_api.c"), "-lddsc"]
    out = _run(cmd)
    if out.returncode != 0:
        pytest.fail(f"building the C peer failed:\n{' '.join(cmd)}\n{out.stdout}{out.stderr}")
    return exe


def _no_core_dumps() -> None:
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))


@dataclass
class PeerRun:
    """The C peer in its own process; stdout's JSON lines are collected by a thread (it can print a lot)."""

    exe: Path
    args: list[str]
    events: list[dict] = field(default_factory=list)

    def __post_init__(self) -> None:
        env = dict(os.environ, CYCLONEDDS_URI=cyclonedds_xml("lo"))
        self.proc = subprocess.Popen([str(self.exe), *self.args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, env=env, preexec_fn=_no_core_dumps)
        self._queue: queue.Queue[dict] = queue.Queue()
        self._stderr: list[str] = []
        self._threads = [threading.Thread(target=self._read_stdout, daemon=True),
                         threading.Thread(target=lambda: self._stderr.extend(self.proc.stderr), daemon=True)]
        for t in self._threads:
            t.start()

    def _read_stdout(self) -> None:
        for line in self.proc.stdout:
            event = json.loads(line)
            self.events.append(event)
            self._queue.put(event)

    @property
    def stderr(self) -> str:
        """What the peer wrote to stderr so far."""
        return "".join(self._stderr)

    def wait_event(self, name: str, timeout: float) -> dict:
        """Return the next event called ``name``; fail the test after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                event = self._queue.get(timeout=left)
            except queue.Empty:
                break
            if event.get("event") == name:
                return event
        pytest.fail(f"C peer {self.args}: no {name!r} event within {timeout} s; rc={self.proc.poll()}, "
                    f"events={self.events[-3:]}, stderr={self.stderr[-2000:]}")

    def finish(self, timeout: float) -> int:
        """Wait for the peer to exit (killed after ``timeout`` s); returns its exit status."""
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=5)
        for t in self._threads:
            t.join(timeout=5)
        return self.proc.returncode

    def of(self, name: str) -> list[dict]:
        """Every event called ``name`` so far."""
        return [e for e in self.events if e.get("event") == name]

    def done(self) -> dict:
        """The peer's final summary (the test fails if it printed none)."""
        found = self.of("done")
        assert found, f"C peer {self.args} ended without a summary: rc={self.proc.returncode}, stderr={self.stderr}"
        return found[-1]


# --------------------------------------------------------------------------------------------------
# 1. LowCmd: our fast path -> the 0.10.x peer


def _lowcmd_sample(k: int, rng: np.random.Generator) -> LowCmdBuffer:
    """Sample ``k``: even ones as the Go2 driver sends them, odd ones with every field random."""
    buf = LowCmdBuffer()
    if k % 2:
        buf.c.reshape(1).view(np.uint8)[:] = rng.integers(0, 256, buf.c.nbytes, dtype=np.uint8)
        for name in ("q", "dq", "tau", "kp", "kd"):
            getattr(buf, name)[:] = rng.uniform(-500.0, 500.0, 20).astype(np.float32)
    else:
        buf.set_low_level_header()
        buf.set_motors_stopped()
        buf.mode[:12] = 1
        buf.q[:12] = DEFAULT_POSE + 0.01 * k
        buf.kp[:12] = 60.0
        buf.kd[:12] = 5.0
        buf.tau[:12] = rng.uniform(-2.0, 2.0, 12)
    buf.sn[0] = k
    return buf


def test_lowcmd_from_our_fast_path_reaches_the_010_peer_intact_with_the_same_crc(peer_exe: Path) -> None:
    loopback_dds()
    domain = free_domain()
    n_wanted = 6
    peer = PeerRun(peer_exe, ["sub-lowcmd", str(domain), str(n_wanted), "10"])
    ready = peer.wait_event("ready", 10)
    assert ready["type"] == LowCmd_.__idl_typename__
    dp = DomainParticipant(domain)
    writer = DataWriter(dp, Topic(dp, "rt/lowcmd", LowCmd_), qos=WRITER_QOS)
    rng = np.random.default_rng(20240610)
    sent: dict[int, tuple[bytes, int]] = {}
    matched = 0
    k = 0
    deadline = time.monotonic() + 10.0
    # Each sample is new (sn[0] = k): the best-effort reader keeps whichever arrive once it has matched us.
    while peer.proc.poll() is None and time.monotonic() < deadline:
        matched = max(matched, writer.get_publication_matched_status().current_count)
        buf = _lowcmd_sample(k, rng)
        frame = bytes(buf.encode())
        sent[k] = (buf.c_bytes(), buf.crc)
        write_raw(writer, frame)
        k += 1
        time.sleep(0.01)
    assert peer.finish(5) == 0, peer.stderr
    done = peer.done()
    assert done["received"] == n_wanted and done["crc_mismatch"] == 0, done
    assert matched >= 1 and done["matched_writers_max"] >= 1, "the 0.10.x reader and our writer never matched"

    got = peer.of("lowcmd")
    assert {e["sn"][0] % 2 for e in got} == {0, 1}, "both kinds of sample should have been received"
    for e in got:
        c_bytes, crc = sent[e["sn"][0]]
        ours = np.frombuffer(c_bytes, dtype=cdr_layout.LOWCMD_C_DTYPE)[0]
        assert e["encap"] == "00010000" and e["ser_size"] == 812, "not the plain little-endian CDR (XCDR1) frame"
        assert e["crc_c"] == crc == e["crc"], f"the 0.10.x peer's CRC {e['crc_c']:#x} differs from ours {crc:#x}"
        assert e["head"] == ours["head"].tolist() and e["level_flag"] == int(ours["level_flag"])
        assert e["mode"] == ours["motor_cmd"]["mode"].tolist()
        for name in ("q", "dq", "tau", "kp", "kd"):
            np.testing.assert_array_equal(np.float32(e[name]), ours["motor_cmd"][name], err_msg=name)
        # Every other field (and zero padding) too: the peer's C struct is byte-identical to ours.
        assert e["c_hex"] == c_bytes.hex()


# --------------------------------------------------------------------------------------------------
# 2. LowState: the 0.10.x peer -> our decoder and the Go2 driver


def _expected_lowstate_q(k: int) -> np.ndarray:
    """Motor positions of the peer's LowState sample ``k`` (the formula in peer.c's fill_lowstate)."""
    return (-1.0 + 0.125 * np.arange(20) + 0.0625 * k).astype(np.float32)


def test_lowstate_from_the_010_peer_decodes_with_a_valid_crc_and_configures_the_driver(peer_exe: Path) -> None:
    loopback_dds()
    domain = free_domain()
    dp = DomainParticipant(domain)
    reader = DataReader(dp, Topic(dp, "rt/lowstate", LowState_), qos=READER_QOS)
    drv = Go2Driver(load_robot_config("go2"), interface="lo", domain=domain, release_sport_mode=False)
    n_samples = 300
    # Two readers: ours above and the driver's; the peer starts publishing once both have matched.
    peer = PeerRun(peer_exe, ["pub-lowstate", str(domain), str(n_samples), "2"])
    ready = peer.wait_event("ready", 10)
    assert ready["type"] == LowState_.__idl_typename__
    assert ready["data_representation"][0] == 0, "the 0.10.x writer should write XCDR1 by default"
    frames: list[bytes] = []
    matched = 0
    try:
        drv.configure()
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            # The peer lingers after its last sample, so one more drain after it exits gets them all.
            finished = peer.proc.poll() is not None
            matched = max(matched, reader.get_subscription_matched_status().current_count)
            frames.extend(take_raw(reader, 32))
            st = drv.read()
            if finished:
                break
            time.sleep(0.002)
        stats = dict(drv.stats)
        tick_last, q_last = st.tick, st.q.copy()
    finally:
        drv.shutdown()
    assert peer.finish(5) == 0, peer.stderr
    done = peer.done()
    assert done["sent"] == n_samples and done["matched_readers"] >= 2, done
    assert matched >= 1, "our reader never matched the 0.10.x writer"

    published = {e["k"]: e for e in peer.of("lowstate")}
    assert len(frames) >= n_samples // 2, f"only {len(frames)} of {n_samples} LowStates arrived"
    buf = LowStateBuffer()
    for frame in frames:
        buf.update(frame)  # raises FrameError unless it is plain little-endian CDR of the right length
        k = int(buf.c["sn"][0])
        assert buf.crc_ok(), f"sample {k}: our CRC check rejects the 0.10.x peer's CRC {buf.crc:#x}"
        assert buf.crc == published[k]["crc"]
        assert buf.head.tolist() == [0xFE, 0xEF] and buf.level_flag == 0xFF
        np.testing.assert_array_equal(buf.q, _expected_lowstate_q(k))
        assert buf.temperature.tolist() == list(range(200, 220)), "unsigned 8-bit temperatures were misread"
        assert int(buf.c["imu_state"]["temperature"]) == 250 and buf.bms_soc == 87
        assert buf.tick == 1000 + 2 * k and buf.power_v == 28.75 and buf.power_a == -2.5
        assert buf.foot_force.tolist() == [-100 * (i + 1) - k for i in range(4)]
        assert int(buf.c["bms_state"]["current"]) == -1234 and int(buf.c["temperature_ntc2"]) == 254
        assert buf.c_bytes().hex() == published[k]["c_hex"], f"sample {k}: C structs differ"

    assert stats.get("crc_errors", 0) == 0 and stats.get("frame_errors", 0) == 0, stats
    assert stats.get("states_valid", 0) > 0, stats
    k_last = (tick_last - 1000) // 2
    assert 0 <= k_last < n_samples and tick_last % 2 == 0, tick_last
    np.testing.assert_array_equal(q_last, _expected_lowstate_q(k_last)[:12])


# --------------------------------------------------------------------------------------------------
# 3. An SDK-style 0.10.x controller drives the fake robot


def test_sdk_style_010_controller_releases_sport_mode_and_stands_the_fake_robot(peer_exe: Path) -> None:
    loopback_dds()
    domain = free_domain()
    stand_s = 4.0
    heights: list[tuple[float, float]] = []
    # In real time: the SDK-style peer paces itself on its own clock and knows nothing of a simulated one.
    with FakeRobotProcess(domain, duration=25, clock="wall") as robot:
        dp = DomainParticipant(domain)
        reader = DataReader(dp, Topic(dp, "rt/sportmodestate", SportModeState_), qos=READER_QOS)
        sport = SportModeStateBuffer()
        peer = PeerRun(peer_exe, ["stand", str(domain), str(stand_s)])
        t0 = time.monotonic()
        while peer.proc.poll() is None and time.monotonic() - t0 < stand_s + 15.0:
            for frame in take_raw(reader):
                heights.append((time.monotonic() - t0, float(sport.update(frame).position[2])))
            time.sleep(0.01)
        rc = peer.finish(5)
        stats = robot.stop()
    done = peer.done()
    assert rc == 0 and done["ok"], f"{done} {peer.stderr[-2000:]}"
    assert done["released"] and done["modes_seen"] == ["normal"], "sport mode was not released through the RPC"
    assert done["lowstate_ok"] > 500 and done["lowstate_bad_crc"] == 0, "the peer rejects the fake robot's CRC"
    assert done["lowcmd_matched"] >= 1 and done["lowstate_matched"] >= 1, done
    assert done["lowcmd_data_representation"][0] == 0, "the 0.10.x writer should write XCDR1 by default"

    assert stats.lowcmd_bad_crc == 0 and stats.lowcmd_bad_frame == 0, stats
    # Delivery is counted, not how many ticks acted: a fake robot the host held up acts on the newest frame of
    # each tick, so on a busy host fewer ticks apply more frames each. The stand below shows they acted.
    assert stats.lowcmd_received >= done["lowcmd_sent"] // 2, stats
    assert stats.lowcmd_valid == stats.lowcmd_received and stats.lowcmd_applied > 0, stats
    assert stats.lowcmd_ignored_sport_mode == 0, "commands arrived before the release"

    h = np.array(heights)
    assert len(h) > 100, f"too few rt/sportmodestate samples: {len(h)}"
    assert h[0, 1] < 0.2, "the fake robot starts lying down"
    last_second = h[h[:, 0] >= h[-1, 0] - 1.0]
    assert last_second[:, 1].min() >= 0.25, f"not standing at the end: {h[::50]}"
    np.testing.assert_allclose(done["q_final"], DEFAULT_POSE, atol=0.25)


# --------------------------------------------------------------------------------------------------
# 4. Type information: what DDS matches readers and writers on


_WIRE_TYPES = ("LowCmd_", "LowState_", "SportModeState_", "Request_", "Response_")


def _typeinfo_bytes(cls: type) -> bytes:
    """Our serialized XTypes TypeInformation for ``cls``, encapsulation header first."""
    return cls.__idl__.get_type_info().serialize(endianness=Endianness.Little, use_version_2=True)


def _type_identity(info: TypeInformation) -> tuple:
    """What DDS matching and type lookup use from a TypeInformation: the minimal and complete type ids and the
    set of ids they depend on (its order is the generator's choice), each with its serialized size."""

    def key(tis: object) -> tuple:
        return tis.type_id.discriminator, bytes(tis.type_id.value), tis.typeobject_serialized_size

    return tuple(
        (key(deps.typeid_with_size), deps.dependent_typeid_count, sorted(key(d) for d in deps.dependent_typeids))
        for deps in (info.minimal, info.complete)
    )


def test_type_names_sizes_and_type_information_equal_the_010_peer(peer_exe: Path) -> None:
    peer = PeerRun(peer_exe, ["typeinfo"])
    assert peer.finish(10) == 0, peer.stderr
    assert peer.done()["dds_version"].startswith("0.10.")
    theirs = {e["type"]: e for e in peer.events if "type" in e}
    sizes = {"LowCmd_": cdr_layout.LOWCMD_C_DTYPE.itemsize, "LowState_": cdr_layout.LOWSTATE_C_DTYPE.itemsize,
             "SportModeState_": cdr_layout.SPORTMODESTATE_C_DTYPE.itemsize}
    for name in _WIRE_TYPES:
        cls = getattr(msgs, name)
        entry = theirs.get(cls.__idl_typename__)
        assert entry is not None, f"{cls.__idl_typename__} missing from the peer's types: {sorted(theirs)}"
        ours = _typeinfo_bytes(cls)
        theirs_info = TypeInformation.deserialize(ours[:4] + bytes.fromhex(entry["typeinfo"]))
        assert _type_identity(theirs_info) == _type_identity(cls.__idl__.get_type_info()), (
            f"{name}: XTypes type identifiers differ from the 0.10.x ones"
        )
        if name in sizes:
            assert entry["c_size"] == sizes[name], f"{name}: C layout size differs (the CRC runs over it)"


def _uint8_lowcmd_type() -> type:
    """LowCmd_ under its wire name but with ``types.uint8`` where the IDL says octet: the known mistake."""
    go = "unitree_go::msg::dds_::"

    def zeros(n: int) -> object:
        return field(default_factory=lambda: [0] * n)

    @dataclass
    @annotate.final
    @annotate.autoid("sequential")
    class MotorCmdU8(IdlStruct, typename=go + "MotorCmd_"):
        mode: types.uint8 = 0
        q: types.float32 = 0.0
        dq: types.float32 = 0.0
        tau: types.float32 = 0.0
        kp: types.float32 = 0.0
        kd: types.float32 = 0.0
        reserve: types.array[types.uint32, 3] = zeros(3)

    @dataclass
    @annotate.final
    @annotate.autoid("sequential")
    class BmsCmdU8(IdlStruct, typename=go + "BmsCmd_"):
        off: types.uint8 = 0
        reserve: types.array[types.uint8, 3] = zeros(3)

    @dataclass
    @annotate.final
    @annotate.autoid("sequential")
    class LowCmdU8(IdlStruct, typename=go + "LowCmd_"):
        head: types.array[types.uint8, 2] = zeros(2)
        level_flag: types.uint8 = 0
        frame_reserve: types.uint8 = 0
        sn: types.array[types.uint32, 2] = zeros(2)
        version: types.array[types.uint32, 2] = zeros(2)
        bandwidth: types.uint16 = 0
        motor_cmd: types.array[MotorCmdU8, 20] = field(default_factory=lambda: [MotorCmdU8() for _ in range(20)])
        bms_cmd: BmsCmdU8 = field(default_factory=BmsCmdU8)
        wireless_remote: types.array[types.uint8, 40] = zeros(40)
        led: types.array[types.uint8, 12] = zeros(12)
        fan: types.array[types.uint8, 2] = zeros(2)
        gpio: types.uint8 = 0
        reserve: types.uint32 = 0
        crc: types.uint32 = 0

    return LowCmdU8


def test_a_uint8_declared_lowcmd_does_not_interoperate_with_the_010_peer(peer_exe: Path) -> None:
    """The control for the checks above: the same message with uint8 instead of octet fails them."""
    wrong = _uint8_lowcmd_type()
    assert wrong.__idl_typename__ == LowCmd_.__idl_typename__
    assert _type_identity(wrong.__idl__.get_type_info()) != _type_identity(LowCmd_.__idl__.get_type_info())

    loopback_dds()
    domain = free_domain()
    peer = PeerRun(peer_exe, ["sub-lowcmd", str(domain), "1", "3"])
    peer.wait_event("ready", 10)
    dp = DomainParticipant(domain)
    writer = DataWriter(dp, Topic(dp, "rt/lowcmd", wrong), qos=WRITER_QOS)
    sample = wrong()
    sample.head, sample.level_flag = [0xFE, 0xEF], 0xFF
    deadline = time.monotonic() + 3.0
    while peer.proc.poll() is None and time.monotonic() < deadline:
        writer.write(sample)
        time.sleep(0.05)
    rc = peer.finish(5)
    # 0.10.2 either never matches such a writer or dies resolving its type; it must never take the sample.
    assert not peer.of("lowcmd"), "a 0.10.x reader accepted a LowCmd declared with uint8 fields"
    if rc == 1:
        assert peer.done()["matched_writers_max"] == 0, "a 0.10.x reader matched a uint8-declared writer"
    else:
        assert rc < 0, f"unexpected exit status {rc}: {peer.stderr[-1000:]}"
