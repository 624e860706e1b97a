"""The scenario table of a whole-body policy imported from Isaac Lab's format, written as a results file.

Builds the Isaac Lab run the import tests use (tests/importers/walking_source.py: the bundled reference actor behind a
whole-body graph in Isaac Lab's type-grouped joint order, with two task-specific terms), imports it with
``masq-deploy import isaaclab ... --map-term ...``, and runs :mod:`policy_table` on the imported file: the same
lockstep table as the bundled policy's, so the two files compare row by row. Needs torch and pyyaml.

Usage: ``python benchmarks/imported_policy_table.py [--out docs/results/imported_wholebody_policy.md]``
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
from pathlib import Path

import policy_table

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests" / "importers"))

from walking_source import MAP_TERMS, write_walking_run  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, help="write the results file here")
    args = parser.parse_args(argv)
    # The imported file stays under runs/ (not in the repository) so the table names it by a path anyone has.
    policy = Path("runs") / "imported" / "isaaclab_wholebody.onnx"
    with tempfile.TemporaryDirectory() as tmp:
        run = write_walking_run(Path(tmp))
        maps = [arg for m in MAP_TERMS for arg in ("--map-term", m)]
        subprocess.run([sys.executable, "-m", "masq_deploy.cli", "import", "isaaclab", str(run), "-o",
                        str(REPO / policy), *maps, "--name", "isaaclab_wholebody"], check=True, cwd=REPO,
                       stdout=subprocess.DEVNULL)
    me = "python benchmarks/imported_policy_table.py" + (f" --out {args.out}" if args.out else "")
    out = ["--out", str(args.out)] if args.out else []
    return policy_table.main(["--policy", str(REPO / policy), *out], command=me)


if __name__ == "__main__":
    sys.exit(main())
