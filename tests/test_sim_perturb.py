"""att sim --perturb: scene changes mid-episode through the simulator's state."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from clients.sim import libero_env as le  # noqa: E402


def test_perturbations_parse_and_name_what_is_wrong() -> None:
    move, remove = le.parse_perturbations("move:akita_black_bowl_1:0.1,-0.05@60; remove:plate_1@80")
    assert (move.kind, move.object_name, move.offset, move.step) == (
        "move",
        "akita_black_bowl_1",
        (0.1, -0.05),
        60,
    )
    assert (remove.kind, remove.object_name, remove.step) == ("remove", "plate_1", 80)
    assert move.spec == "move:akita_black_bowl_1:0.1,-0.05@60" and remove.spec == "remove:plate_1@80"
    for bad, match in (
        ("push:bowl@3", "is not move"),
        ("move:bowl@3", "needs DX,DY"),
        ("move:bowl:0.1@3", "needs DX,DY"),
        ("move:bowl:2.0,0@3", "at most 0.5 m"),
        ("move:bowl:nan,0@3", "finite"),
        ("remove:bowl:0.1,0@3", "no offset"),
        ("remove:../etc@3", "letters, digits"),
        ("move:bowl:0.1,0@-3", "is not move"),
        (" ; ", "no perturbation"),
    ):
        with pytest.raises(le.LiberoEnvError, match=match):
            le.parse_perturbations(bad)


def test_cli_checks_the_perturbation_when_parsed(capsys) -> None:
    from tools.cli import main

    with pytest.raises(SystemExit):
        main(["sim", "--suites", "libero_object", "--report", "r", "--perturb", "move:bowl@3"])
    assert "needs DX,DY" in capsys.readouterr().err


@pytest.mark.slow
def test_move_and_remove_an_object_through_the_simulators_state() -> None:
    task = le.list_tasks("libero_object")[0]
    env = le.LiberoEpisodeEnv(task, render=False, max_steps=6, settle_steps=1)
    try:
        names = sorted(env.raw_env.env.objects_dict)
        moved, removed = names[0], names[1]
        with pytest.raises(le.LiberoEnvError, match="has no object 'nothing_1'"):
            env.set_perturbations(le.parse_perturbations("remove:nothing_1@1"))
        env.set_perturbations(le.parse_perturbations(f"move:{moved}:0.1,-0.05@2;remove:{removed}@3"))
        env.reset(0)

        def position(name: str) -> np.ndarray:
            robosuite = env.raw_env.env  # its sim is rebuilt by a hard reset
            joint = robosuite.objects_dict[name].joints[0]
            return np.array(robosuite.sim.data.get_joint_qpos(joint)[:3])

        start = {name: position(name) for name in (moved, removed)}
        for _ in range(2):
            env.step(le.NOOP_ACTION)
        assert np.allclose(position(moved), start[moved], atol=5e-3)  # nothing yet
        env.step(le.NOOP_ACTION)  # the move happens before env step 2 runs
        np.testing.assert_allclose(position(moved)[:2] - start[moved][:2], [0.1, -0.05], atol=0.01)
        env.step(le.NOOP_ACTION)
        assert position(removed)[0] - start[removed][0] > 19.0  # off the table, out of every camera
        assert [p.kind for p in env.applied] == ["move", "remove"]
        env.reset(0)  # a new episode starts from the init state, perturbed again at the same steps
        assert env.applied == [] and np.allclose(position(moved), start[moved], atol=5e-3)
    finally:
        env.close()
