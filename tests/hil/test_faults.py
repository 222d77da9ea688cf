"""The fault-injection campaign: every scenario of hil/faults/scenarios.py as a test, on one SITL stack.

``latentpilot-sim`` and ``latentpilot-onboard`` run as processes on loopback with the fault proxies between
them (hil/faults/stack.py). The campaign runs once per module, for the scenarios whose tests were selected
(``-k lidar`` runs only the LiDAR ones), at the simulator's real time with a few seconds of fault each; each
test then asserts its scenario's documented behaviour (the checks of its ``ScenarioResult``: detection and
safe-state times with margins for a loaded 2-core machine, the Hold / tolerate / refuse / wait outcome, the
recovery, control kept, and no collision in the simulator's log).

Time: 2-3 minutes for all scenarios when the SITL keeps real time (measured on the shared 2-core VM at a
load average of 8-10, the stack at a raised priority). Every wait in a scenario has a deadline (2 minutes at
most); no scenario starts after ``CAMPAIGN_BUDGET_S``, so even a machine far too slow ends with a report
of what ran well inside the test's timeout.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.faults.runner import run_campaign, write_report
from hil.faults.scenarios import SCENARIOS, ScenarioResult

pytestmark = [pytest.mark.slow, pytest.mark.network]

CAMPAIGN_BUDGET_S = 1200.0  # ~6x the nominal campaign; the longest scenario adds at most ~6 min after it


@pytest.fixture(scope="module")
def campaign(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> dict[str, ScenarioResult]:
    selected = {
        item.callspec.params["name"]
        for item in request.session.items
        if getattr(item, "module", None) is request.module
        and hasattr(item, "callspec")
        and "name" in item.callspec.params
    }
    out = tmp_path_factory.mktemp("faults")
    results = run_campaign([s.name for s in SCENARIOS if s.name in selected], out, budget_s=CAMPAIGN_BUDGET_S)
    write_report(results, out)
    return {r.name: r for r in results}


@pytest.mark.timeout(1800)  # the campaign runs in the first test's set-up: CAMPAIGN_BUDGET_S + one scenario
@pytest.mark.parametrize("name", [s.name for s in SCENARIOS])
def test_fault_scenario(campaign: dict[str, ScenarioResult], name: str) -> None:
    res = campaign[name]
    failed = [check for check, ok in res.checks.items() if not ok]
    assert res.passed, (
        f"{name}: {res.outcome}; failed checks {failed}; detect {res.detect_s} s, safe {res.safe_s} s, "
        f"recover {res.recover_s} s, collisions {res.collisions}; notes {res.notes}"
    )
    if res.boot_window_s is not None or res.group != "inputs":
        assert res.collisions == 0, f"{name}: collisions {res.collisions} (None: the simulator log had none)"


def test_report_table_has_one_row_per_scenario(tmp_path: Path) -> None:
    from hil.faults.runner import markdown_table

    rows = [ScenarioResult(s.name, s.group, s.fault, s.expected, outcome="x", passed=True) for s in SCENARIOS]
    table = markdown_table(rows)
    assert table.count("\n") == len(SCENARIOS) + 2
