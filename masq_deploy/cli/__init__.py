"""The ``masq-deploy`` command line: thin verbs that parse, call the library and print.

Each verb lives in its own module and registers itself with :func:`command`. Errors the user can fix
(a bad file, a bad flag, a robot that does not answer) print one line and exit non-zero.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable
from typing import Any

from masq_deploy import __version__
from masq_deploy.errors import MasqDeployError

#: name -> (help, add_arguments, run). Filled by the @command decorator of each verb module.
_COMMANDS: dict[str, tuple[str, Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]] = {}

#: Modules that define verbs; imported lazily so ``masq-deploy --help`` stays fast and torch-free.
_VERB_MODULES = (
    "masq_deploy.cli.config_cmd",
    "masq_deploy.cli.export_cmd",
    "masq_deploy.cli.import_cmd",
    "masq_deploy.cli.sim_cmd",
    "masq_deploy.cli.run_cmd",
    "masq_deploy.cli.check_cmd",
    "masq_deploy.cli.calibrate_cmd",
    "masq_deploy.cli.view_cmd",
    "masq_deploy.cli.report_cmd",
    "masq_deploy.cli.remote_cmd",
    "masq_deploy.cli.reference_cmd",
    "masq_deploy.cli.service_cmd",
)

#: Exit codes.
EXIT_OK, EXIT_ERROR, EXIT_USAGE = 0, 1, 2


def command(name: str, help: str, add_arguments: Callable[[argparse.ArgumentParser], None]) -> Callable:  # noqa: A002
    """Register a verb: decorate a function ``run(args) -> int``; ``add_arguments`` declares its flags."""

    def deco(run: Callable[[argparse.Namespace], int]) -> Callable[[argparse.Namespace], int]:
        _COMMANDS[name] = (help, add_arguments, run)
        return run

    return deco


class _Parser(argparse.ArgumentParser):
    """An argparse parser whose errors are one line naming the verb and pointing at --help.

    Flags are taken whole only: argparse's prefix matching would let ``--dur`` stand for ``--duration``, and a
    command line kept somewhere (a service unit, a script) could change meaning when a later version adds a flag
    with the same beginning.
    """

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("allow_abbrev", False)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    """The full parser with every registered verb."""
    for module in _VERB_MODULES:
        importlib.import_module(module)
    parser = _Parser(prog="masq-deploy", description="Deploy MASQ quadruped policies to the Unitree Go2.")
    parser.add_argument("--version", action="version", version=f"masq-deploy {__version__}")
    sub = parser.add_subparsers(dest="verb", metavar="VERB", parser_class=_Parser)
    for name, (help_text, add, _run) in _COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        add(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``masq-deploy`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.verb is None:
        parser.print_help()
        return EXIT_USAGE
    _help, _add, run = _COMMANDS[args.verb]
    try:
        return run(args)
    except MasqDeployError as exc:
        print(f"masq-deploy {args.verb}: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"masq-deploy {args.verb}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
