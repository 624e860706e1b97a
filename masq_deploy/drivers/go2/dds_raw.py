"""Raw DDS I/O: already serialized samples to a cyclonedds-python ``DataWriter`` and from a ``DataReader``.

``DataWriter.write`` serializes its argument and hands the bytes to the C layer; :func:`write_raw` does only the
second step, and :func:`take_raw` takes the bytes without deserializing them. The frames are those of
:mod:`~masq_deploy.drivers.go2.codec`.
"""

from __future__ import annotations

from typing import Any

from cyclonedds._clayer import ddspy_take, ddspy_write, ddspy_write_ts
from cyclonedds.core import DDSException, InstanceState, SampleState, ViewState

_ANY_STATE = SampleState.Any | ViewState.Any | InstanceState.Any


def write_raw(writer: Any, frame: bytes | bytearray | memoryview, timestamp_ns: int | None = None) -> None:
    """Publish an already serialized sample through a cyclonedds-python ``DataWriter``.

    ``DataWriter.write`` serializes its argument and hands the bytes to the C layer; this does only the
    second step. The frame must be a whole serialized sample of the writer's topic type, header included,
    with a length that is a multiple of 4 (true for every frame this module produces).

    Args:
        writer: A ``cyclonedds.pub.DataWriter``.
        frame: Serialized sample, e.g. ``LowCmdBuffer.encode()``.
        timestamp_ns: The sample's DDS source timestamp (ns); the writer's clock of day when None.

    Raises:
        cyclonedds.core.DDSException: the C layer refused the write.
    """
    ret = ddspy_write(writer._ref, frame) if timestamp_ns is None else ddspy_write_ts(writer._ref, frame, timestamp_ns)
    if ret < 0:
        raise DDSException(ret, f"while writing a raw sample on {writer!r}")


def take_raw(reader: Any, max_samples: int = 16) -> list[bytes]:
    """Take serialized samples from a cyclonedds-python ``DataReader`` without deserializing them.

    Samples without data (dispose or unregister notifications) are dropped.

    Args:
        reader: A ``cyclonedds.sub.DataReader``.
        max_samples: Most samples to take in one call.

    Returns:
        The samples' bytes, header included, oldest first; empty if none is waiting.

    Raises:
        cyclonedds.core.DDSException: the C layer refused the take.
    """
    return [data for data, _ in take_raw_stamped(reader, max_samples)]


def take_raw_stamped(reader: Any, max_samples: int = 16) -> list[tuple[bytes, int]]:
    """:func:`take_raw`, each sample with its source timestamp: when the writer wrote it, in ns since the Unix epoch
    on the writer's clock (its ``CLOCK_REALTIME``)."""
    ret = ddspy_take(reader._ref, _ANY_STATE, max_samples)
    if isinstance(ret, int):
        raise DDSException(ret, f"while taking raw samples from {reader!r}")
    return [(data, info.source_timestamp) for data, info in ret if info.valid_data]
