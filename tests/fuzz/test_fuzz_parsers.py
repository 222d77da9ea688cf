"""Short fuzz run of every outside-facing parser (CI): hypothesis drives the long run's harnesses.

Each parser gets raw bytes and the structured generator of ``benchmarks.fuzz_targets`` (valid messages and
files with hostile values, damaged frames), a few inputs per example, then the recovery probe: a valid input
must still be processed correctly. The property and the harnesses are documented in
``benchmarks/fuzz_targets.py``; the 100 000-input run is ``python -m benchmarks.fuzz_parsers``
(docs/reliability.md). ``LATENTPILOT_FUZZ_EXAMPLES`` raises the example count for a longer local run.
"""

from __future__ import annotations

import os
import random

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from benchmarks.fuzz_targets import Target, all_targets, lidar_kit, time_limit

pytestmark = pytest.mark.fuzz

_EXAMPLES = int(os.environ.get("LATENTPILOT_FUZZ_EXAMPLES", "0"))
# derandomize: CI runs the same examples every time (a new finding belongs to the long run, not to an
# unrelated commit); the long run explores with its own seed.
_FUZZ = settings(
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=list(HealthCheck),
)
_TARGETS = all_targets()
# Examples per target: the slow harnesses (a frame of packets per probe, files on disk) get fewer.
_BUDGET = {
    "sim_bridge_mavlink": 150,
    "sim_bridge_mavlink_signed": 100,
    "onboard_mavlink": 150,
    "onboard_mavlink_signed": 100,
    "groundstation_mavlink": 150,
    "lidar_packets": 100,
    "mission_file": 200,
    "model_contract": 300,
    "dataset_manifest": 100,
}
# Per input, including the probe; far above the slowest measured (~0.06 s), so only a real hang trips it.
_TIME_LIMIT_S = 5.0


def _examples(name: str) -> int:
    return _EXAMPLES or _BUDGET[name]


def _run(target: Target, inputs: list[bytes]) -> None:
    harness = target.make()
    try:
        for data in inputs:
            with time_limit(_TIME_LIMIT_S):
                harness.feed(data)
        with time_limit(_TIME_LIMIT_S):
            harness.check()
    finally:
        harness.close()


def test_every_budgeted_target_exists() -> None:
    assert set(_BUDGET) == set(_TARGETS)


@pytest.mark.parametrize("name", list(_TARGETS))
def test_structured_inputs(name: str) -> None:
    """Generated inputs (valid structure, hostile values) are accepted or rejected cleanly."""
    target = _TARGETS[name]

    @settings(_FUZZ, max_examples=_examples(name))
    @given(rnd=st.randoms(use_true_random=False), n=st.integers(1, 4))
    def run(rnd: random.Random, n: int) -> None:
        _run(target, [target.generate(rnd) for _ in range(n)])

    run()


@pytest.mark.parametrize("name", [n for n in _TARGETS if n != "lidar_packets"])
def test_raw_bytes(name: str) -> None:
    """Arbitrary bytes (and junk before a valid input) never break a parser."""
    target = _TARGETS[name]

    @settings(_FUZZ, max_examples=max(50, _examples(name) // 3))
    @given(data=st.lists(st.binary(max_size=400), min_size=1, max_size=3))
    def run(data: list[bytes]) -> None:
        _run(target, data)

    run()


def test_raw_lidar_packets_of_the_right_size() -> None:
    """Random packets of exactly the metadata's size reach the field decoding, and are dropped cleanly."""
    target = _TARGETS["lidar_packets"]
    size = int(lidar_kit().pf.lidar_packet_size)

    # 12.6 kB is past what hypothesis draws from its buffer; a seeded generator makes the bytes instead.
    @settings(_FUZZ, max_examples=max(30, _examples("lidar_packets") // 3))
    @given(seed=st.integers(0, 2**64 - 1), n=st.integers(1, 3))
    def run(seed: int, n: int) -> None:
        rnd = random.Random(seed)
        _run(target, [rnd.randbytes(size) for _ in range(n)])

    run()
