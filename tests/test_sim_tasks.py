"""Which instruction a LIBERO-PRO episode carries: the variant's own where it rewrites it (lan, task)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

from clients.sim.libero_env import bddl_language, list_tasks  # noqa: E402


def test_language_and_task_variants_carry_their_bddl_instruction() -> None:
    base = list_tasks("libero_object", "base")
    lan = list_tasks("libero_object", "lan")
    task = list_tasks("libero_object", "task")
    assert len(base) == len(lan) == len(task) == 10  # the loops below check every task of the suite
    for b, v in zip(base, lan, strict=True):
        assert v.language == bddl_language(v.bddl_file) != b.language  # the paraphrase reaches the policy
    for v in task:
        assert v.language == bddl_language(v.bddl_file)
        with open(v.bddl_file) as handle:
            goal = handle.read().split("(:goal", 1)[1]
        # the instruction names the object the success predicate checks (task 0: cream cheese, not the soup)
        target = v.language.split("pick the ", 1)[1].split(" and place", 1)[0].replace(" ", "_")
        assert f"{target}_1" in goal, (v.language, goal)
    assert task[0].language == "pick the cream cheese and place it in the basket"
    assert base[0].language == "pick up the alphabet soup and place it in the basket"


def test_swap_and_object_variants_keep_the_base_instruction() -> None:
    base = [t.language for t in list_tasks("libero_spatial", "base")]
    assert len(base) == 10 and all(base)  # two empty task lists would compare equal
    for variant in ("swap", "object"):
        assert [t.language for t in list_tasks("libero_spatial", variant)] == base
