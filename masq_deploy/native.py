"""The package's compiled parts, and the one switch that keeps them all out.

Three hot paths of the control tick have a C twin, built from the sources beside them when the package is installed:
the Go2 wire codec (``masq_deploy.drivers.go2._wire``, see :mod:`~masq_deploy.drivers.go2.compiled`), the state
estimator's update (``masq_deploy.runtime._estimate``, see :mod:`~masq_deploy.runtime.estimator`) and the
supervisor's per-tick limits (``masq_deploy.safety._limits``, see :mod:`~masq_deploy.safety.limits`). The Python code
beside each stays the reference, and the tests compare the two, bit for bit. A part that was not built (no C
compiler at install time) is replaced by its Python code; so is every part while :data:`PURE_PYTHON_ENV` is set.
"""

from __future__ import annotations

import importlib
import os
from types import ModuleType

PURE_PYTHON_ENV = "MASQ_DEPLOY_PURE_PYTHON"
"""Environment variable: any value but empty or ``0`` keeps every compiled part out."""


def pure_python_asked() -> bool:
    """Whether the environment keeps the compiled parts out (:data:`PURE_PYTHON_ENV`)."""
    return os.environ.get(PURE_PYTHON_ENV, "") not in ("", "0")


def load(name: str) -> ModuleType | None:
    """The compiled module ``name``, or None where it was not built or :data:`PURE_PYTHON_ENV` is set."""
    if pure_python_asked():
        return None
    try:
        return importlib.import_module(name)
    except ImportError:
        return None


def pick(module: ModuleType | None, name: str, compiled: bool | None, who: str, missing: str) -> ModuleType | None:
    """The compiled module an object ``who`` runs, as its ``compiled`` argument asks: None (False, or where it is not
    there), the module (True, or None where it is there). ``compiled=True`` where it is not there is an error: ``who``,
    then ``missing`` (what to say of it), then why."""
    if compiled is False:
        return None
    if module is None and compiled:
        raise RuntimeError(f"{who}(compiled=True): {missing}: {describe(None, name)}")
    return module


def describe(module: ModuleType | None, name: str) -> str:
    """Which code runs for a part whose compiled module ``name`` is ``module`` (loaded or None), in words."""
    if module is not None:
        return f"compiled ({name})"
    if pure_python_asked():
        return f"pure Python ({PURE_PYTHON_ENV} is set)"
    return "pure Python (not built at install: no C compiler?)"


def describe_choice(running: bool, module: ModuleType | None, name: str) -> str:
    """:func:`describe` for one object that runs the compiled part or not (``running``): the Python form while the
    compiled one is there was asked for by the object's maker."""
    if not running and module is not None:
        return "pure Python (asked for)"
    return describe(module if running else None, name)
