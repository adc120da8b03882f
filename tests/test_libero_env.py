"""Observation / action mapping of clients.sim.libero_env against raw LIBERO observations."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from clients.sim import libero_env as le  # noqa: E402


def test_benchmark_names_and_errors() -> None:
    assert le.benchmark_name("libero_spatial") == "libero_spatial"
    assert le.benchmark_name("libero_spatial", "swap") == "libero_spatial_swap"
    assert le.benchmark_name("libero_goal", "lan") == "libero_goal_lan"
    with pytest.raises(le.LiberoEnvError, match="suite"):
        le.benchmark_name("libero_nope")
    with pytest.raises(le.LiberoEnvError, match="variant"):
        le.benchmark_name("libero_object", "env")
    with pytest.raises(le.LiberoEnvError, match="variant"):
        le.benchmark_name("libero_90", "swap")


def test_list_tasks_base_and_variant() -> None:
    base = le.list_tasks("libero_object")
    swap = le.list_tasks("libero_object", "swap")
    assert len(base) == 10 and len(swap) == 10
    for t in base + swap:
        assert os.path.isfile(t.bddl_file), t.bddl_file
        assert t.n_init_states == 50
        assert t.max_steps == 280
    assert base[0].benchmark == "libero_object" and swap[0].benchmark == "libero_object_swap"
    assert base[0].bddl_file != swap[0].bddl_file
    states = le.init_states(base[0])
    assert states.shape[0] == 50 and states.dtype == np.float64
    # A swap variant moves objects: its initial states are not the base ones.
    assert not np.allclose(states, le.init_states(swap[0]))


def test_quat_to_axis_angle() -> None:
    np.testing.assert_allclose(le.quat_to_axis_angle(np.array([0.0, 0.0, 0.0, 1.0])), np.zeros(3))
    half = np.sqrt(0.5)
    np.testing.assert_allclose(
        le.quat_to_axis_angle(np.array([0.0, 0.0, half, half])), [0, 0, np.pi / 2], atol=1e-9
    )
    np.testing.assert_allclose(
        le.quat_to_axis_angle(np.array([1.0, 0.0, 0.0, 0.0])), [np.pi, 0, 0], atol=1e-9
    )


@pytest.fixture(scope="module")
def rendered_env():
    task = le.list_tasks("libero_object")[0]
    env = le.LiberoEpisodeEnv(task, render=True, image_size=64, settle_steps=2)
    yield env
    env.close()


def test_rendered_observation_mapping(rendered_env: le.LiberoEpisodeEnv) -> None:
    obs = rendered_env.reset(1)
    raw = rendered_env.last_raw_obs
    assert set(obs) == {"images", "state", "instruction"}
    assert obs["instruction"] == rendered_env.task.language and obs["instruction"]
    assert set(obs["images"]) == {"image", "wrist_image"}
    for cam, key in le.CAMERAS.items():
        img = obs["images"][cam]
        assert img.shape == (64, 64, 3) and img.dtype == np.uint8 and img.flags["C_CONTIGUOUS"]
        np.testing.assert_array_equal(img, raw[key][::-1, ::-1])
        # Upright means the raw frame's top-left is now the bottom-right.
        np.testing.assert_array_equal(img[-1, -1], raw[key][0, 0])
        assert not np.array_equal(img, raw[key])
    state = obs["state"]
    assert state.shape == (8,) and state.dtype == np.float32
    np.testing.assert_allclose(state[:3], raw["robot0_eef_pos"], rtol=1e-6)
    np.testing.assert_allclose(
        state[3:6], le.quat_to_axis_angle(raw["robot0_eef_quat"]), rtol=1e-5, atol=1e-6
    )
    np.testing.assert_allclose(state[6:], raw["robot0_gripper_qpos"], rtol=1e-5, atol=1e-7)


def test_rendered_step_moves_eef_and_validates_action(rendered_env: le.LiberoEpisodeEnv) -> None:
    obs0 = rendered_env.reset(0)
    # +z action moves the end-effector up (world frame delta control).
    for _ in range(3):
        obs, success, done = rendered_env.step(np.array([0, 0, 1.0, 0, 0, 0, -1.0]))
    assert not success and not done and rendered_env.steps == 3
    assert obs["state"][2] > obs0["state"][2] + 0.005
    with pytest.raises(le.LiberoEnvError, match="action"):
        rendered_env.step(np.zeros(6))
    with pytest.raises(le.LiberoEnvError, match="action"):
        rendered_env.step(np.array([np.nan, 0, 0, 0, 0, 0, 0]))
    with pytest.raises(le.LiberoEnvError, match="init_state_index"):
        rendered_env.reset(50)


def test_camera_less_env_and_step_limit() -> None:
    task = le.list_tasks("libero_spatial")[0]
    env = le.LiberoEpisodeEnv(task, render=False, max_steps=3, settle_steps=1)
    try:
        obs = env.reset(0)
        assert obs["images"] == {}
        assert obs["state"].shape == (8,) and obs["state"].dtype == np.float32
        done = False
        n = 0
        while not done:
            obs, success, done = env.step(le.NOOP_ACTION)
            n += 1
        assert n == 3 and not success
        with pytest.raises(RuntimeError, match="reset"):
            env.step(le.NOOP_ACTION)
    finally:
        env.close()
