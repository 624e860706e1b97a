"""``masq-deploy view RUN_DIR|RECORDING``: open a run's recording in the rerun viewer.

The native viewer by default; ``--web`` serves the web viewer on 127.0.0.1 and prints its address.
``--remote ENDPOINT`` views a robot's live telemetry over the zenoh link instead (that module provides it).
Every server started here binds 127.0.0.1.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from masq_deploy.cli import argtypes, command
from masq_deploy.errors import ConfigError
from masq_deploy.telemetry.rerun_sink import LOOPBACK, RECORDING_NAME, rerun_executable, viewer_env, web_viewer_url


def _add(p: argparse.ArgumentParser) -> None:
    p.add_argument("target", nargs="?", type=Path, metavar="RUN_DIR|RECORDING",
                   help="a run directory (its telemetry.rrd) or an .rrd file")
    p.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 instead of the native one")
    p.add_argument("--web-port", type=argtypes.port, default=9090, help="web viewer port (default 9090)")
    p.add_argument("--grpc-port", type=argtypes.port, default=9876,
                   help="the viewer's gRPC port on 127.0.0.1 (default 9876)")
    p.add_argument("--remote", default=None, metavar="ENDPOINT",
                   help="view a robot's live telemetry over zenoh, e.g. tcp/192.168.123.18:7447")
    try:  # the flags the zenoh link reads along with --remote; without zenoh installed, there is no --remote
        from masq_deploy.remote.viewer import add_view_remote_arguments
    except ImportError:
        return
    add_view_remote_arguments(p)


def resolve_recording(target: Path) -> Path:
    """The ``.rrd`` file a RUN_DIR or RECORDING argument names.

    Raises:
        ConfigError: nothing there, a directory without a recording, or a file that is not a rerun recording.
    """
    path = target / RECORDING_NAME if target.is_dir() else target
    if target.is_dir() and not path.is_file():
        raise ConfigError(f"{target}: no {RECORDING_NAME} in this directory")
    if not path.exists():
        raise ConfigError(f"{path}: no such file or directory")
    if not path.is_file() or path.suffix != ".rrd":
        raise ConfigError(f"{path}: not a rerun recording (expected an .rrd file or a run directory)")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic[:3] != b"RRF":
        raise ConfigError(f"{path}: not a rerun recording (bad header)")
    return path


def viewer_command(recording: Path, *, web: bool, web_port: int, grpc_port: int) -> list[str]:
    """The ``rerun`` command line that opens ``recording`` with every server on loopback."""
    cmd = [rerun_executable(), str(recording), "--bind", LOOPBACK, "--port", str(grpc_port)]
    if web:
        cmd += ["--web-viewer", "--web-viewer-port", str(web_port)]
    return cmd


@command("view", help="open a run's recording in the rerun viewer (native, or --web on 127.0.0.1)",
         add_arguments=_add)
def view(args: argparse.Namespace) -> int:
    """Start the viewer on the recording and wait for it to exit."""
    if args.remote:
        from masq_deploy.remote.viewer import view_remote  # zenoh, an optional dependency

        return view_remote(args)
    if args.target is None:
        raise ConfigError("give a run directory or an .rrd file (or --remote ENDPOINT)")
    recording = resolve_recording(args.target)
    cmd = viewer_command(recording, web=args.web, web_port=args.web_port, grpc_port=args.grpc_port)
    if args.web:
        grpc = f"rerun+http://{LOOPBACK}:{args.grpc_port}/proxy"
        print(f"web viewer: {web_viewer_url(args.web_port, grpc)}  (Ctrl-C to stop)", flush=True)
    try:
        proc = subprocess.Popen(cmd, env=viewer_env())
    except OSError as exc:
        raise ConfigError(f"could not start the rerun viewer {cmd[0]!r}: {exc}") from None
    try:
        return proc.wait()
    except KeyboardInterrupt:
        proc.terminate()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
        print("masq-deploy view: stopped", file=sys.stderr)
        return 0
