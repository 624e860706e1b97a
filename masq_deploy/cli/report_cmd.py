"""``masq-deploy report RUN_DIR``: the gait report of a run, ``report.png`` and ``report.txt`` in the run directory."""

from __future__ import annotations

import argparse
from pathlib import Path

from masq_deploy.cli import command
from masq_deploy.telemetry.recording import RecordingError
from masq_deploy.telemetry.report import write_report
from masq_deploy.telemetry.rerun_sink import RECORDING_NAME


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run directory (holding telemetry.rrd)")
    p.add_argument("-q", "--quiet", action="store_true", help="print only the paths written")


@command("report", help="write the gait report (report.png, report.txt) of a recorded run", add_arguments=_add)
def report(args: argparse.Namespace) -> int:
    """Read the run's recording and run files, write the report, print its numbers."""
    run_dir: Path = args.run_dir
    if not run_dir.is_dir():
        raise RecordingError(f"{run_dir}: not a run directory")
    if not (run_dir / RECORDING_NAME).is_file():
        raise RecordingError(f"{run_dir}: no {RECORDING_NAME} (was the run recorded with --no-record?)")
    png, txt, _ = write_report(run_dir)
    if not args.quiet:
        print(txt.read_text(encoding="utf-8"), end="")
    print(f"wrote {png}")
    print(f"wrote {txt}")
    return 0
