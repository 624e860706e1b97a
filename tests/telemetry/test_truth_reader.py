"""The ground-truth reader keeps every sample of a burst its slow poller has not taken yet (real CycloneDDS)."""

from __future__ import annotations

import time

from dds_helpers import free_domain, loopback_dds

from masq_deploy.config import load_robot_config
from masq_deploy.drivers.go2 import rpc
from masq_deploy.drivers.go2.codec import SportModeStateBuffer
from masq_deploy.drivers.go2.dds_raw import write_raw
from masq_deploy.drivers.go2.msgs import SportModeState_
from masq_deploy.telemetry.truth_reader import TruthReader


def test_a_second_of_samples_waits_for_a_poll_that_comes_late() -> None:
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.topic import Topic

    loopback_dds()
    domain = free_domain()
    topic = load_robot_config("go2").dds.sportstate_topic
    reader = TruthReader(topic, domain, "lo", same_clock=True)
    dp = DomainParticipant(domain)
    writer = DataWriter(dp, Topic(dp, topic, SportModeState_), qos=rpc.WRITER_QOS)
    deadline = time.monotonic() + 10.0
    while not writer.get_matched_subscriptions() and time.monotonic() < deadline:
        time.sleep(0.01)
    assert writer.get_matched_subscriptions(), "the reader never matched"
    sample = SportModeStateBuffer()
    # 100 samples, as the fake robot sends a second of them, while the reader's process is busy elsewhere: the
    # rerun writer polls the truth between the snapshots it writes, and on a loaded host falls that far behind.
    for k in range(100):
        sample.stamp_sec, sample.stamp_nanosec = k // 100, (k % 100) * 10_000_000
        sample.position[:] = (0.01 * k, 0.0, 0.3)
        write_raw(writer, sample.encode())
        time.sleep(0.002)
    got: list = []
    while len(got) < 100 and time.monotonic() < deadline:
        time.sleep(0.05)
        got += reader.poll()
    reader.close()
    assert [round(t * 100) for t, *_ in got] == list(range(100))
    assert got[-1][1][0] == 0.99
