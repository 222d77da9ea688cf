"""Every command the README and the user docs show still parses, and the cheap ones run as written.

The commands come from the fenced ``bash`` blocks of ``README.md`` and ``docs/*.md`` (not ``docs/results/``,
whose commands record what was run). Each one that starts one of this project's programs (a
``latentpilot-*`` console script or ``python -m <module of this project>``) is handed to that program's own
``main`` with the parser stopped right after it accepts the arguments: a renamed or removed flag fails here,
not in a user's shell. Commands shown as fragments (with ``...``) are skipped. The README's quick start and
the one-liners that only write files are run as written, in a temporary directory standing in for a fresh
clone.
"""

from __future__ import annotations

import argparse
import importlib
import re
import shlex
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
_FENCE = re.compile(r"^```(bash|sh|shell|console)\s*$")
_SCRIPTS: dict[str, str] = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
_PROJECT_PACKAGES = ("onboard", "sim_bridge", "training", "hil", "groundstation", "benchmarks")


@dataclass(frozen=True)
class Command:
    """One documented invocation of a program of this project."""

    source: str
    program: str
    target: str
    argv: tuple[str, ...]

    def __str__(self) -> str:
        return f"{self.source}: {self.program} {shlex.join(self.argv)}"


def _shell_lines(path: Path) -> Iterator[str]:
    """The logical lines of the file's shell blocks (continuations joined)."""
    inside = False
    pending = ""
    for line in path.read_text().splitlines():
        if not inside:
            inside = bool(_FENCE.match(line.strip()))
            continue
        if line.strip().startswith("```"):
            inside = False
            continue
        body = line.rstrip()
        if body.endswith("\\"):
            pending += body[:-1] + " "
            continue
        yield pending + body
        pending = ""


def _segments(line: str) -> Iterator[list[str]]:
    """The simple commands of one shell line, split at ``&&``, ``||``, ``;``, ``|`` and ``&``."""
    lexer = shlex.shlex(line, posix=True, punctuation_chars="&|;")
    lexer.whitespace_split = True
    lexer.commenters = "#"
    current: list[str] = []
    for token in lexer:
        if token in ("&&", "||", ";", "|", "&", ";;"):
            if current:
                yield current
            current = []
        else:
            current.append(token)
    if current:
        yield current


def _program(words: list[str]) -> tuple[str, str, list[str]] | None:
    """(program, entry point ``module:function``, argv) when ``words`` starts a program of this project."""
    while words and (words[0] == "sudo" or "=" in words[0].split("/")[0]):
        words = words[1:]
    if words[:3] == ["ip", "netns", "exec"]:
        words = words[4:]
    if not words:
        return None
    name = words[0].removeprefix(".venv/bin/")
    if name in _SCRIPTS:
        return name, _SCRIPTS[name], words[1:]
    if name in ("python", "python3") and len(words) > 2 and words[1] == "-m":
        module = words[2]
        if module.split(".")[0] in _PROJECT_PACKAGES:
            if module == "hil.pin" and "--" in words:
                # `python -m hil.pin --cores 1 -- <command>`: the pinned command is the one documented.
                return _program(words[words.index("--") + 1 :])
            return f"python -m {module}", f"{module}:main", words[3:]
    return None


def documented_commands() -> list[Command]:
    """Every documented invocation of a program of this project, in file order."""
    found: list[Command] = []
    for path in DOCS:
        for line in _shell_lines(path):
            for words in _segments(line):
                parsed = _program(words)
                if parsed is None or "..." in parsed[2]:
                    continue
                program, target, argv = parsed
                found.append(Command(str(path.relative_to(ROOT)), program, target, tuple(argv)))
    return found


class _Accepted(Exception):
    def __init__(self, namespace: argparse.Namespace) -> None:
        super().__init__("arguments accepted")
        self.namespace = namespace


_COMMANDS = documented_commands()


def test_the_docs_show_the_programs_they_document() -> None:
    # Guards the extraction itself: if the fences or the prefixes change, this test, not silence, says so.
    programs = {c.program for c in _COMMANDS}
    assert {
        "latentpilot-sim",
        "latentpilot-onboard",
        "latentpilot-gcs",
        "latentpilot-train-pipeline",
    } <= programs
    assert len(_COMMANDS) >= 30


@pytest.mark.parametrize("command", _COMMANDS, ids=str)
def test_documented_command_parses(
    command: Command, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    original = argparse.ArgumentParser.parse_args

    def parse_then_stop(self: argparse.ArgumentParser, *args: Any, **kwargs: Any) -> argparse.Namespace:
        raise _Accepted(original(self, *args, **kwargs))

    monkeypatch.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
    module, function = command.target.split(":")
    main = getattr(importlib.import_module(module), function)
    wants_help = "--help" in command.argv or "-h" in command.argv
    try:
        main(list(command.argv))
    except _Accepted:
        assert not wants_help
    except SystemExit as exc:
        err = capsys.readouterr().err
        assert wants_help and exc.code == 0, f"{command} was refused: {err.strip()}"
    else:
        pytest.fail(f"{command} returned without parsing its arguments")


def test_readme_quick_start_is_the_two_commands_and_ci_runs_the_second() -> None:
    quick = [words for line in _shell_lines(ROOT / "README.md") for words in _segments(line)]
    assert quick[:2] == [["bash", "scripts/demo.sh"], ["bash", ".ci/run"]]
    assert (ROOT / "scripts" / "demo.sh").is_file()
    ci = (ROOT / ".ci" / "run").read_text()
    assert "scripts/bootstrap.sh" in ci and "pytest" in ci


def test_readme_lint_and_type_commands_cover_every_package() -> None:
    text = (ROOT / "README.md").read_text()
    mypy = re.search(r"\.venv/bin/mypy ([\w ]+)", text)
    assert mypy is not None
    packages = set(mypy.group(1).split())
    ci = re.search(r"\.venv/bin/mypy ([\w ]+)", (ROOT / ".ci" / "run").read_text())
    assert ci is not None
    assert packages == set(ci.group(1).split())


@pytest.mark.slow
def test_go_to_goal_one_liner_runs_as_written_on_a_fresh_clone(tmp_path: Path) -> None:
    lines = [line for line in _shell_lines(ROOT / "docs" / "onboard.md") if "build_go_to_goal_agent" in line]
    assert lines, "docs/onboard.md no longer shows the go-to-goal agent one-liner"
    words = next(_segments(lines[0]))
    assert words[0] == ".venv/bin/python"
    proc = subprocess.run(
        [sys.executable, *words[1:]], cwd=tmp_path, capture_output=True, text=True, timeout=120, check=False
    )
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "out" / "agent.onnx").stat().st_size > 0


@pytest.mark.slow
@pytest.mark.network
def test_simulator_command_runs_as_written_on_a_fresh_clone(
    tmp_path: Path, udp_ports: dict[str, int]
) -> None:
    shown = [c for c in _COMMANDS if c.source == "docs/simulator.md" and c.program == "latentpilot-sim"]
    command = next(c for c in shown if "--help" not in c.argv)
    # As written, plus a short duration and free loopback ports in place of PX4's (other tests may hold them).
    ports = [
        f"--onboard-port={udp_ports['onboard']}",
        f"--onboard-bind-port={udp_ports['onboard_bind']}",
        f"--gcs-port={udp_ports['gcs']}",
        f"--gcs-bind-port={udp_ports['gcs_bind']}",
        f"--lidar-port={udp_ports['lidar']}",
    ]
    script = Path(sys.executable).parent / "latentpilot-sim"
    proc = subprocess.run(
        [str(script), *command.argv, "--duration", "1", "--speed", "4", "--host", "127.0.0.1", *ports],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert any((tmp_path / "out").iterdir()), "the simulator wrote nothing under out/"


def test_source_paths_the_docs_name_exist() -> None:
    # A module that moves must take its mentions in the user docs along (results files record history).
    named = {
        m.group(1)
        for path in [*DOCS, ROOT / "onboard" / "models" / "MODEL_CARD.md"]
        for m in re.finditer(
            r"`((?:onboard|sim_bridge|training|hil|groundstation|benchmarks|configflags)/[\w/]+\.py)`",
            path.read_text(),
        )
    }
    assert len(named) > 20
    assert sorted(p for p in named if not (ROOT / p).exists()) == []
