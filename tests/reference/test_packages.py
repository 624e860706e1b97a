"""The two packages of the reference policy: evaluation stands alone, training builds on it, never the reverse."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import masq_deploy

PACKAGE = Path(masq_deploy.__file__).parent
EVALUATION = sorted(f"masq_deploy.evaluation.{p.stem}" for p in (PACKAGE / "evaluation").glob("*.py")
                    if p.stem != "__init__")
#: The training modules that score or collect with the expert alone, without a student.
EXPERT = ["masq_deploy.training.dagger", "masq_deploy.training.episodes", "masq_deploy.training.recipe"]


def _imported_without_torch(modules: list[str]) -> list[str]:
    """Import ``modules`` in a fresh interpreter where ``import torch`` fails; the package modules it loaded."""
    code = ("import sys\nsys.modules['torch'] = None\n" + "".join(f"import {m}\n" for m in modules)
            + "print('\\n'.join(m for m in sys.modules if m.startswith('masq_deploy.')))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout.split()


def test_the_evaluation_imports_without_torch_and_without_the_training() -> None:
    loaded = _imported_without_torch(EVALUATION)
    assert set(EVALUATION) <= set(loaded)
    assert not [m for m in loaded if m.startswith("masq_deploy.training")]


def test_the_expert_is_scored_and_collects_without_torch() -> None:
    assert set(EXPERT) <= set(_imported_without_torch(EXPERT))


def test_no_evaluation_module_names_the_training() -> None:
    # Deferred imports too: the dependency runs one way only.
    found = []
    for path in sorted((PACKAGE / "evaluation").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            found += [f"{path.name}: {n}" for n in names if n.startswith("masq_deploy.training")]
    assert not found, found
