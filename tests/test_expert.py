"""The scripted expert solves a LIBERO pick-and-place task from its official initial state (env's predicate)."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from clients.sim.libero_env import LiberoEpisodeEnv, list_tasks  # noqa: E402
from tools.expert.expert import (  # noqa: E402
    ExpertConfig,
    PickPlaceExpert,
    UnsupportedTask,
    parse_goals,
    run_expert,
    yaw_for_finger_axis,
)


def test_yaw_puts_the_finger_axis_along_the_direction() -> None:
    for u in ([0.0, 1.0], [1.0, 0.0], [np.sqrt(0.5), np.sqrt(0.5)], [0.0, -1.0]):
        yaw = yaw_for_finger_axis(np.array(u))
        axis = np.array([-np.sin(yaw), np.cos(yaw)])  # world y rotated by yaw
        assert abs(abs(axis @ np.array(u)) - 1.0) < 1e-9
        assert -np.pi / 2 <= yaw < np.pi / 2


def test_config_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="max_retries"):
        ExpertConfig(max_retries=-1)


@pytest.fixture(scope="module")
def object_env():
    env = LiberoEpisodeEnv(list_tasks("libero_object")[2], render=False)
    yield env
    env.close()


def test_expert_solves_libero_object_task_from_its_initial_state(object_env: LiberoEpisodeEnv) -> None:
    # "pick up the salad dressing and place it in the basket": success is the env's own 'in' predicate.
    goals = parse_goals(object_env.raw_env)
    assert [(g.relation, g.obj, g.target) for g in goals] == [
        ("in", "salad_dressing_1", "basket_1_contain_region")
    ]
    result = run_expert(object_env, 0)
    assert result.success, result.failure
    assert object_env.raw_env.check_success()
    assert 0 < result.steps < object_env.max_steps
    assert result.actions.shape == (result.steps, 7) and result.actions.dtype == np.float32
    assert np.abs(result.actions).max() <= 1.0


def test_doing_nothing_does_not_succeed(object_env: LiberoEpisodeEnv) -> None:
    # The same scene without the expert: the predicate stays false, so the success above is the expert's.
    object_env.reset(0)
    for _ in range(20):
        _, success, _ = object_env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
    assert not success


def test_non_pick_and_place_goal_is_refused_with_the_reason() -> None:
    goal_tasks = list_tasks("libero_goal")
    drawer = next(t for t in goal_tasks if t.language.startswith("open the middle drawer"))
    env = LiberoEpisodeEnv(drawer, render=False)
    try:
        with pytest.raises(UnsupportedTask, match="open"):
            PickPlaceExpert(env.raw_env)
    finally:
        env.close()
