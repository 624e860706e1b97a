"""Which wire codec runs: the compiled one (``_wire``, built from ``_wire.c`` when the package is installed) or the
pure-Python one in :mod:`~masq_deploy.drivers.go2.crc` and :mod:`~masq_deploy.drivers.go2.codec`.

Both give the same bytes; the tests run both on the same frames. The compiled one is the default wherever it was
built: a LowState check and a LowCmd encode are then one call each instead of a dozen. Where it was not built (no C
compiler at install time), or with ``MASQ_DEPLOY_PURE_PYTHON=1`` in the environment, the Python one runs.

Each buffer and CRC object picks its codec when it is made, from :data:`WIRE` as it stands then.
"""

from __future__ import annotations

import os
from types import ModuleType

PURE_PYTHON_ENV = "MASQ_DEPLOY_PURE_PYTHON"
"""Environment variable: any value but empty or ``0`` keeps the compiled codec out."""


def pure_python_asked() -> bool:
    """Whether the environment keeps the compiled codec out (:data:`PURE_PYTHON_ENV`)."""
    return os.environ.get(PURE_PYTHON_ENV, "") not in ("", "0")


def _load() -> ModuleType | None:
    if pure_python_asked():
        return None
    try:
        from masq_deploy.drivers.go2 import _wire
    except ImportError:
        return None
    return _wire


WIRE: ModuleType | None = _load()
"""The compiled codec module, or None where the pure-Python one runs."""


def describe() -> str:
    """The codec in use, in words (for run summaries and benchmark reports)."""
    if WIRE is not None:
        return "compiled (masq_deploy.drivers.go2._wire)"
    if pure_python_asked():
        return f"pure Python ({PURE_PYTHON_ENV} is set)"
    return "pure Python (the compiled codec was not built at install: no C compiler?)"
