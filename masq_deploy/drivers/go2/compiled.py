"""Which wire codec runs: the compiled one (``_wire``, built from ``_wire.c`` when the package is installed) or the
pure-Python one in :mod:`~masq_deploy.drivers.go2.crc` and :mod:`~masq_deploy.drivers.go2.codec`.

Both give the same bytes; the tests run both on the same frames. The compiled one is the default wherever it was
built: a LowState check and a LowCmd encode are then one call each instead of a dozen. Where it was not built (no C
compiler at install time), or with ``MASQ_DEPLOY_PURE_PYTHON=1`` in the environment (:mod:`masq_deploy.native`),
the Python one runs.

Each buffer and CRC object picks its codec when it is made, from :data:`WIRE` as it stands then.
"""

from __future__ import annotations

from types import ModuleType

from masq_deploy import native
from masq_deploy.native import PURE_PYTHON_ENV, pure_python_asked

__all__ = ["PURE_PYTHON_ENV", "WIRE", "describe", "pure_python_asked"]

_NAME = "masq_deploy.drivers.go2._wire"

WIRE: ModuleType | None = native.load(_NAME)
"""The compiled codec module, or None where the pure-Python one runs."""


def describe() -> str:
    """The codec in use, in words (for run summaries and benchmark reports)."""
    return native.describe(WIRE, _NAME)
