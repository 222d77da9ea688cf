"""The package dependency rules of docs/DESIGN.md ("Dependency rules"), read from the source with ast.

Every import counts, including the ones inside functions: a lazy import is still a dependency of the vehicle's
install or of the layer the package claims to be.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("configflags", "onboard", "sim_bridge", "groundstation", "hil", "training", "benchmarks")


def _imports(package: str) -> dict[str, set[str]]:
    """Module path -> the fully qualified project modules it imports (absolute imports only)."""
    found: dict[str, set[str]] = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        names: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                names.update(a.name for a in node.names)
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                # `from onboard.io import px4_modes` may name a module: keep the full dotted name.
                names.update(f"{node.module}.{a.name}" for a in node.names)
        found[str(path.relative_to(ROOT))] = {n for n in names if n.split(".")[0] in PACKAGES}
    return found


def _offenders(package: str, allowed: set[str], allowed_modules: frozenset[str] = frozenset()) -> list[str]:
    return sorted(
        f"{path}: {name}"
        for path, names in _imports(package).items()
        for name in names
        if name.split(".")[0] not in allowed | {package}
        and not any(name == m or name.startswith(f"{m}.") for m in allowed_modules)
    )


def test_configflags_imports_only_the_standard_library() -> None:
    assert _offenders("configflags", set()) == []


def test_onboard_imports_nothing_from_the_other_packages() -> None:
    assert _offenders("onboard", {"configflags"}) == []


def test_simulator_imports_nothing_from_onboard() -> None:
    assert _offenders("sim_bridge", {"configflags"}) == []


def test_ground_station_imports_only_the_mode_table_and_the_recorder_from_onboard() -> None:
    tables = frozenset({"onboard.io.px4_modes", "onboard.recording"})
    assert _offenders("groundstation", {"configflags", "sim_bridge"}, tables) == []


def test_hil_sits_below_training() -> None:
    assert _offenders("hil", {"configflags", "onboard", "sim_bridge", "groundstation"}) == []


@pytest.mark.parametrize("package", PACKAGES)
def test_no_package_cycle(package: str) -> None:
    graph = {p: {n.split(".")[0] for names in _imports(p).values() for n in names} - {p} for p in PACKAGES}
    seen: set[str] = set()
    frontier = set(graph[package])
    while frontier:
        nxt = frontier.pop()
        assert nxt != package, f"{package} imports itself back through {sorted(seen)}"
        if nxt not in seen:
            seen.add(nxt)
            frontier |= graph[nxt]
