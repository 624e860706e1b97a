"""Numeric flags of every verb: nonsense is argparse's one-line usage error (exit 2), never a traceback from deep
inside (a CycloneDDS error for --domain 300) and never silently accepted (--duration -1)."""

from __future__ import annotations

import argparse
import os
import subprocess
import sys

import pytest

from masq_deploy.cli import argtypes, build_parser, main

EXPORT = ["export", "actor.pt", "--spec", "spec.toml", "-o", "out.onnx"]

BAD = [
    (["dry-run", "--domain", "300"], "argument --domain: expected a whole number from 0 to 232, got '300'"),
    (["dry-run", "--domain", "-5"], "argument --domain: expected a whole number from 0 to 232, got '-5'"),
    (["dry-run", "--domain", "233"], "argument --domain: expected a whole number from 0 to 232, got '233'"),
    (["dry-run", "--domain", "1.5"], "argument --domain: expected a whole number from 0 to 232, got '1.5'"),
    (["run", "--domain", "300"], "argument --domain: expected a whole number from 0 to 232, got '300'"),
    (["sim", "--domain", "-1"], "argument --domain: expected a whole number from 0 to 232, got '-1'"),
    (["dry-run", "--duration", "-1"], "argument --duration: expected a number of seconds > 0, got '-1'"),
    (["dry-run", "--duration", "0"], "argument --duration: expected a number of seconds > 0, got '0'"),
    (["run", "--duration", "nan"], "argument --duration: expected a number of seconds > 0, got 'nan'"),
    (["run", "--duration", "inf"], "argument --duration: expected a number of seconds > 0, got 'inf'"),
    (["sim", "--duration", "-1"], "argument --duration: expected a number of seconds > 0, got '-1'"),
    (["run", "--cpu", "-1"], "argument --cpu: expected a CPU this process may run on"),
    (["dry-run", "--cpu", "100000"], "argument --cpu: expected a CPU this process may run on"),
    (["sim", "--noise", "-0.1"], "argument --noise: expected a number >= 0, got '-0.1'"),
    (["sim", "--drop-rate", "1"], "argument --drop-rate: expected a number >= 0 and < 1, got '1'"),
    (["sim", "--drop-rate", "-0.5"], "argument --drop-rate: expected a number >= 0 and < 1, got '-0.5'"),
    (["sim", "--latency", "-0.01"], "argument --latency: expected a number of seconds >= 0, got '-0.01'"),
    (["sim", "--seed", "-1"], "argument --seed: expected a whole number from 0 to 4294967295, got '-1'"),
    (["sim", "--parent-pid", "0"], "argument --parent-pid: expected a whole number >= 1, got '0'"),
    (["check", "--latency", "-2"], "argument --latency: expected a number of seconds > 0, got '-2'"),
    (["evaluate", "--trials", "0"], "argument --trials: expected a whole number from 1 to 1000, got '0'"),
    (["evaluate", "--seed", "-3"], "argument --seed: expected a whole number from 0 to 4294967295, got '-3'"),
    (["train-reference", "--minutes", "0"], "argument --minutes: expected a number of minutes > 0, got '0'"),
    (["train-reference", "--minutes", "-5"], "argument --minutes: expected a number of minutes > 0, got '-5'"),
    (["train-reference", "--workers", "-1"], "argument --workers: expected a whole number from 0 to 64, got '-1'"),
    (["train-reference", "--hidden", "0"], "argument --hidden: expected a whole number from 1 to 4096, got '0'"),
    (["train-reference", "--seed", "x"], "argument --seed: expected a whole number from 0 to 4294967295, got 'x'"),
    (["train-reference", "--shards", "0"], "argument --shards: expected a whole number from 1 to 8, got '0'"),
    ([*EXPORT, "--steps", "0"], "argument --steps: expected a whole number >= 1, got '0'"),
    ([*EXPORT, "--atol", "-1"], "argument --atol/--tol: expected a number >= 0, got '-1'"),
    ([*EXPORT, "--rtol", "nan"], "argument --rtol: expected a number >= 0, got 'nan'"),
    ([*EXPORT, "--seed", "-1"], "argument --seed: expected a whole number from 0 to 4294967295, got '-1'"),
    (["view", "--web-port", "70000"], "argument --web-port: expected a whole number from 1 to 65535, got '70000'"),
    (["view", "--grpc-port", "0"], "argument --grpc-port: expected a whole number from 1 to 65535, got '0'"),
]


@pytest.mark.parametrize(("argv", "message"), BAD, ids=[" ".join(a[-3:]) for a, _ in BAD])
def test_a_nonsense_number_is_a_one_line_usage_error(argv: list[str], message: str,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"masq-deploy {argv[0]}: error: ") and message in err, err


@pytest.mark.parametrize("argv", [["dry-run", "--domain", "300"], ["dry-run", "--duration", "-1"],
                                  ["sim", "--domain", "-5"]])
def test_the_installed_command_line_says_so_in_one_line_without_a_traceback(argv: list[str]) -> None:
    proc = subprocess.run([sys.executable, "-m", "masq_deploy.cli", *argv], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr and "error: argument" in proc.stderr
    assert proc.stdout == ""


def _parse(argv: list[str]) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def test_values_at_the_edges_of_each_range_are_accepted() -> None:
    assert _parse(["dry-run", "--domain", "0"]).domain == 0
    assert _parse(["run", "--domain", "232", "--duration", "0.5"]).domain == 232
    assert _parse(["sim", "--drop-rate", "0", "--latency", "0", "--noise", "0", "--seed", "0"]).drop_rate == 0.0
    assert _parse(["sim", "--drop-rate", "0.99"]).drop_rate == pytest.approx(0.99)
    cpu = min(os.sched_getaffinity(0))
    assert _parse(["run", "--cpu", str(cpu)]).cpu == cpu
    assert _parse(["check", "--latency"]).latency == 10.0 and _parse(["check"]).latency is None
    assert _parse(["evaluate", "--trials", "1000"]).trials == 1000
    assert _parse([*EXPORT, "--steps", "1", "--tol", "1e-12"]).atol == 1e-12  # --tol: the former name of --atol
    assert _parse(["view", "--web-port", "65535"]).web_port == 65535
    assert _parse(["train-reference", "--workers", "0"]).workers == 0


def test_defaults_pass_their_own_types() -> None:
    sim = _parse(["sim"])
    assert (sim.domain, sim.duration, sim.seed, sim.drop_rate) == (1, None, 0, 0.0)
    run = _parse(["dry-run"])
    assert (run.domain, run.duration, run.cpu) == (None, None, None)


def test_no_verb_of_its_own_declares_a_bare_int_or_float_flag() -> None:
    # A bare type=int or type=float takes -5, 1e9 and nan alike. Left as they are: sim --answer-timeout, refused in
    # one line by the verb itself (tests/drivers/test_sim_time.py holds that message), and the --duration of
    # `view --remote`, declared by masq_deploy/remote/viewer.py.
    allowed = {("sim", "--answer-timeout"), ("view", "--duration")}
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    bare = {
        (verb, action.option_strings[-1] if action.option_strings else action.dest)
        for verb, p in sub.choices.items()
        for action in p._actions
        if action.type in (int, float)
    }
    assert bare <= allowed, bare - allowed


def test_the_shared_types_refuse_what_they_should() -> None:
    for parse, text in ((argtypes.dds_domain, "233"), (argtypes.seconds, "0"), (argtypes.seconds, "1e400"),
                        (argtypes.port, "65536"), (argtypes.pid, "-1"), (argtypes.non_negative, "-inf")):
        with pytest.raises(argparse.ArgumentTypeError):
            parse(text)
    assert argtypes.seconds("1e-3") == 1e-3 and argtypes.dds_domain(" 7 ") == 7


def test_the_sim_help_names_every_fault_the_fake_robot_knows() -> None:
    from masq_deploy.cli.sim_cmd import FAULT_KINDS
    from masq_deploy.drivers.mujoco_sim.fault_injection import ScheduledFault

    assert FAULT_KINDS.split(", ") == list(ScheduledFault.KINDS)


@pytest.mark.parametrize("argv", [["dry-run", "--dur", "3"], ["run", "--policy-inlin"], ["evaluate", "--scen", "zero"],
                                  ["sim", "--dom", "5"]])
def test_a_flag_is_taken_whole_never_by_its_beginning(argv: list[str], capsys: pytest.CaptureFixture[str]) -> None:
    # argparse would take '--dur' for '--duration': a command line kept in a service unit or a script could then
    # change meaning when a later version adds a flag with the same beginning.
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"unrecognized arguments: {argv[1]}" in err, err
