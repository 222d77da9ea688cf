"""The rollout pool on Ray: a local instance's actors fly the records of one process, in the order of the specs."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator

import numpy as np
import pytest

from onboard.testing_models import build_go_to_goal_agent, build_test_encoder
from sim_bridge.worlds import make_world
from training.agent.rollout import EpisodeRecord, EpisodeSpec, RolloutConfig
from training.agent.rollout_pool import ModelFiles, RolloutPool

pytestmark = pytest.mark.slow  # Ray's start and the actors' imports (MuJoCo, numba, onnxruntime): ~10-30 s

# Short episodes: a 1 s cap, the go-to-goal student mixed with the expert (beta 0.5) towards the pillar.
ROLLOUT = RolloutConfig(max_time_s=1.0)
BETA = 0.5
# Per-call wall-clock times: they differ from run to run, whoever flies.
TIMING_FIELDS = {"tsdf_s", "encode_s", "agent_s", "expert_tick_s", "planning_s", "wall_s"}


def _specs(n: int) -> list[EpisodeSpec]:
    world = make_world("pillar", 0)
    return [
        EpisodeSpec(world, np.array([0.0, 0.0, 1.5]), np.array([0.5 * k - 1.0, 7.0, 1.5]), 10 + k, 20 + k)
        for k in range(n)
    ]


def _assert_same_record(a: EpisodeRecord, b: EpisodeRecord) -> None:
    for f in dataclasses.fields(EpisodeRecord):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name in TIMING_FIELDS:
            assert type(x) is type(y), f.name
            if isinstance(x, list) and isinstance(y, list):
                assert len(x) == len(y), f.name
        elif f.name == "windows":
            assert len(x) == len(y)
            for w, v in zip(x, y, strict=True):
                for g in dataclasses.fields(w):
                    np.testing.assert_array_equal(getattr(w, g.name), getattr(v, g.name), err_msg=g.name)
        elif isinstance(x, np.ndarray):
            assert x.dtype == y.dtype, f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert x == y, f.name


@pytest.fixture(scope="module")
def models(tmp_path_factory: pytest.TempPathFactory) -> ModelFiles:
    root = tmp_path_factory.mktemp("models")
    build_test_encoder(root / "encoder.onnx")
    build_go_to_goal_agent(root / "agent.onnx")
    return ModelFiles.of(root / "encoder.onnx", root / "agent.onnx")


@pytest.fixture(scope="module")
def inline_records(models: ModelFiles) -> list[EpisodeRecord]:
    with RolloutPool(ROLLOUT, workers=1) as pool:
        return pool.fly(models, _specs(3), BETA)


@pytest.fixture(scope="module")
def ray_pool() -> Iterator[RolloutPool]:
    ray = pytest.importorskip("ray")
    assert not ray.is_initialized(), "another test left Ray running"
    pool = RolloutPool(ROLLOUT, workers=2, ray_address="local")
    try:
        yield pool
    finally:
        pool.close()
        if ray.is_initialized():  # the pool failed to shut it down: do not leak it into later tests
            ray.shutdown()


@pytest.mark.timeout(240)
def test_ray_actors_fly_the_records_of_one_process_in_the_order_of_the_specs(
    models: ModelFiles, inline_records: list[EpisodeRecord], ray_pool: RolloutPool
) -> None:
    assert ray_pool.backend == "ray"
    records = list(ray_pool.fly_each(models, _specs(3), BETA))
    assert len(records) == 3
    assert len({(r.ticks, r.final_goal_distance_m) for r in inline_records}) == 3  # the episodes do differ
    for a, b in zip(inline_records, records, strict=True):
        _assert_same_record(a, b)
    # The records came back as the caller's own arrays, not read-only views into the object store.
    assert records[0].positions_enu_m.flags.writeable
    # The actors are kept across calls (their models stay open): a second call flies the same again.
    again = ray_pool.fly(models, _specs(3)[1:], BETA)
    for a, b in zip(inline_records[1:], again, strict=True):
        _assert_same_record(a, b)


@pytest.mark.timeout(240)
def test_an_episodes_exception_or_an_early_stop_cancels_and_close_shuts_down_the_ray_it_started(
    models: ModelFiles, inline_records: list[EpisodeRecord], ray_pool: RolloutPool
) -> None:
    import ray

    good = _specs(1)[0]
    bad = dataclasses.replace(good, world=None)  # type: ignore[arg-type]  # the simulator cannot reset
    flown = ray_pool.fly_each(models, [good, bad, good, good], BETA)
    # The bad episode fails at once, while the good one before it still flies: that one comes first.
    _assert_same_record(inline_records[0], next(flown))
    with pytest.raises(AttributeError):
        next(flown)
    # The caller stops after the first record: the actors still flying an episode are killed.
    stopped = ray_pool.fly_each(models, _specs(3), BETA)
    _assert_same_record(inline_records[0], next(stopped))
    stopped.close()
    assert len(ray_pool._actors) < 2
    # ... and replaced at the next call: the pool flies on.
    _assert_same_record(inline_records[1], ray_pool.fly(models, _specs(2)[1:], BETA)[0])
    assert ray.is_initialized()
    ray_pool.close()
    assert not ray.is_initialized()
