"""The documents stay true to the tree: every ``masq-deploy`` command line and flag they quote parses with the real
command line, every relative link points at a file (and heading) that exists, and the README stays short."""

from __future__ import annotations

import argparse
import contextlib
import functools
import io
import re
import shlex
from collections.abc import Iterator
from pathlib import Path

import pytest

from masq_deploy.cli import build_parser

REPO = Path(__file__).resolve().parent.parent
DOCS = sorted([REPO / "README.md", REPO / "CHANGELOG.md", REPO / "masq_deploy/assets/policies/README.md",
               *(REPO / "docs").rglob("*.md")])
README_MAX_LINES = 150

#: Placeholders a document writes for a value the reader fills in, and a value of the right type for each.
PLACEHOLDERS = {"N": "3", "S": "1", "SECONDS": "10", "VX,VY,WZ": "0.5,0,0", "STD": "0.01", "P": "0.1",
                "MOTOR:RAD": "0:0.1", "CLOCK": "sim", "T:KIND[:ARGS][:DUR]": "3:push:0,60,0:0.2", "VERB": "run",
                "FORMAT": "isaaclab"}
FENCE = re.compile(r"^\s*(```|~~~)")
CODE_SPAN = re.compile(r"(?<!`)`([^`\n]+)`(?!`)")
LINK = re.compile(r"!?\[[^\]\n]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$")
PROGRAMS = ("masq-deploy", ".venv/bin/masq-deploy")


def rel(path: Path) -> str:
    return str(path.relative_to(REPO))


def blocks(text: str) -> Iterator[tuple[int, str, bool]]:
    """(line number, line, inside a fenced code block) for every line of a Markdown text."""
    fenced = False
    for n, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
            continue
        yield n, line, fenced


def code_lines(text: str) -> Iterator[tuple[int, str]]:
    """Each shell line of the fenced blocks (continuations joined) and each inline code span outside them."""
    pending, start = "", 0
    for n, line, fenced in blocks(text):
        if fenced:
            stripped = line.strip().removeprefix("$ ")
            if stripped.endswith("\\"):
                pending, start = pending + stripped[:-1] + " ", start or n
                continue
            yield (start or n), pending + stripped
            pending, start = "", 0
        else:
            for span in CODE_SPAN.findall(line):
                yield n, span.replace("\\|", "|")


def commands(text: str) -> Iterator[tuple[int, list[str]]]:
    """The arguments after ``masq-deploy`` of every command a text quotes (comments, chains and pipes split off)."""
    for n, line in code_lines(text):
        try:
            words = shlex.split(line, comments=True)
        except ValueError:
            continue
        command: list[str] = []
        for word in [*words, "&&"]:
            if word in ("&&", "||", "|", ";"):
                if command and command[0] in PROGRAMS and len(command) > 1:
                    yield n, command[1:]
                command = []
            else:
                command.append(word)


def filled(args: list[str]) -> list[str]:
    """The arguments with each placeholder (``<run dir>``, ``N``, ``[--flag]``, ``...``) given a usable value."""
    out = []
    for arg in args:
        if arg in ("...", "[...]"):
            continue
        if arg.startswith("[") and arg.endswith("]") and arg not in PLACEHOLDERS:
            arg = arg[1:-1]
        arg = re.sub(r"<[^>]*>", "x", arg)
        out.append(PLACEHOLDERS.get(arg, arg))
    return out


@functools.cache
def parser() -> argparse.ArgumentParser:
    return build_parser()


@functools.cache
def every_flag() -> frozenset[str]:
    """Every option string of every verb, and the top level's."""
    flags = set(parser()._option_string_actions)
    for action in parser()._subparsers._group_actions:  # type: ignore[union-attr]
        for sub in action.choices.values():
            flags |= set(sub._option_string_actions)
    return frozenset(flags)


def verbs() -> frozenset[str]:
    return frozenset(name for action in parser()._subparsers._group_actions  # type: ignore[union-attr]
                     for name in action.choices)


def parse_error(args: list[str]) -> str | None:
    """None when the real parser takes ``args`` whole (unknown flags fail), else what it said. A verb alone
    (``masq-deploy inspect`` in a sentence) names the verb: it must exist."""
    if len(args) == 1 and not args[0].startswith("-"):
        return None if args[0] in verbs() else f"no verb {args[0]!r}"
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            parser().parse_args(args)
    except SystemExit as exc:
        if exc.code not in (0, None):
            return err.getvalue().strip() or f"exit {exc.code}"
    return None


def slug(heading: str) -> str:
    """The anchor GitHub gives a heading."""
    text = re.sub(r"`|\*|_(?=\W)|(?<=\W)_", "", heading.strip().lower())
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


@functools.cache
def anchors(path: Path) -> frozenset[str]:
    return frozenset(slug(m[1]) for _n, line, fenced in blocks(path.read_text())
                     if not fenced and (m := HEADING.match(line)))


@pytest.mark.parametrize("doc", DOCS, ids=rel)
def test_every_command_a_document_quotes_parses_with_the_cli(doc: Path) -> None:
    text = doc.read_text()
    bad = [f"{rel(doc)}:{n}: masq-deploy {' '.join(args)}: {why}"
           for n, args in commands(text) if (why := parse_error(filled(args)))]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("doc", DOCS, ids=rel)
def test_every_flag_a_document_quotes_is_a_flag_of_the_cli(doc: Path) -> None:
    bad = []
    for n, line, fenced in blocks(doc.read_text()):
        for span in [] if fenced else CODE_SPAN.findall(line):
            flag = span.split()[0].split("=")[0]
            if re.fullmatch(r"--[a-z][a-z0-9-]*", flag) and flag not in every_flag():
                bad.append(f"{rel(doc)}:{n}: {flag} is no flag of any masq-deploy verb")
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("doc", DOCS, ids=rel)
def test_every_relative_link_points_at_a_file_that_exists(doc: Path) -> None:
    bad = []
    for n, line, fenced in blocks(doc.read_text()):
        for target in [] if fenced else LINK.findall(CODE_SPAN.sub("", line)):
            if re.match(r"[a-z][a-z0-9+.-]*:", target):
                continue
            file, _, anchor = target.partition("#")
            path = (doc.parent / file).resolve() if file else doc
            if not path.exists():
                bad.append(f"{rel(doc)}:{n}: {target}: no such file")
            elif anchor and path.suffix == ".md" and anchor not in anchors(path):
                bad.append(f"{rel(doc)}:{n}: {target}: no heading #{anchor} in {rel(path)}")
    assert not bad, "\n".join(bad)


def test_the_readme_is_short() -> None:
    lines = len((REPO / "README.md").read_text().splitlines())
    assert lines <= README_MAX_LINES, f"README.md has {lines} lines; the rest belongs under docs/"


def test_every_results_file_names_the_command_that_made_it() -> None:
    missing = [rel(p) for p in sorted((REPO / "docs/results").glob("*.md")) if "Generated by `" not in p.read_text()]
    assert not missing, f"results files without their command: {missing}"


def test_the_checks_catch_a_stale_command_a_stale_flag_and_a_placeholder() -> None:
    assert parse_error(filled(["dry-run", "--auto", "--duration", "8"])) is None
    assert parse_error(filled(["evaluate", "--trials", "N", "[--hil]"])) is None
    assert parse_error(["dry-run", "--no-such-flag"]) is not None
    assert parse_error(["no-such-verb"]) is not None and parse_error(["inspect"]) is None
    assert "--hil" in every_flag() and "--no-such-flag" not in every_flag()
    text = "```sh\nmasq-deploy report runs/x   # a comment\n```\nand `masq-deploy check --latency 60`\n"
    found = list(commands(text))
    assert found == [(2, ["report", "runs/x"]), (4, ["check", "--latency", "60"])]
    assert slug("Keyboard and remote") == "keyboard-and-remote" and slug("`--trials N` sweeps") == "--trials-n-sweeps"


TEST_REF = re.compile(r"\b(tests/[\w/]+\.py)(?:::(\w+))?")


@pytest.mark.parametrize("doc", DOCS, ids=rel)
def test_every_cited_test_exists(doc: Path) -> None:
    """A test a document names as proof (``tests/x.py::test_y``) is still there."""
    missing = []
    for path, name in TEST_REF.findall(doc.read_text()):
        source = REPO / path
        if not source.is_file():
            missing.append(path)
        elif name and not re.search(rf"^\s*(async )?def {name}\(", source.read_text(), re.MULTILINE):
            missing.append(f"{path}::{name}")
    assert not missing, f"{rel(doc)} cites tests that do not exist: {missing}"
