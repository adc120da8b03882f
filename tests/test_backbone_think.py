"""Think output parsing (paper Fig. 2): good, partial and garbage generations; never raises."""

from __future__ import annotations

import pytest

from backbone.think import ENRICHED_TEMPLATE, THINK_PROMPT, parse_think_output, think_prompt


def test_prompt_is_the_fig2_template():
    prompt = think_prompt("  put the bowl on the plate ")
    assert prompt.startswith(
        'You are the reasoning module of a robot.\nThe task is: "put the bowl on the plate"'
    )
    for line in (
        "Objects: <[color, type] of relevant objects>",
        "Target: <the object the task refers to>",
        "Steps: <list of task subgoals>",
        "Be concrete and brief. Do not add anything else.",
    ):
        assert line in prompt
    assert "{instruction}" in THINK_PROMPT and "Plan: {subgoals}." in ENRICHED_TEMPLATE


def test_good_generation_with_numbered_steps():
    raw = "Objects: [red, mug], [white, plate]\nTarget: red mug\nSteps:\n1. pick up the red mug\n2. place it on the plate\n"
    r = parse_think_output(raw, "put the red mug on the plate.")
    assert r.parsed and r.parse_error == ""
    assert r.objects == "[red, mug], [white, plate]" and r.target == "red mug"
    assert r.steps == ["pick up the red mug", "place it on the plate"]
    assert r.enriched_instruction == (
        "put the red mug on the plate. Objects: [red, mug], [white, plate]. Target: red mug. "
        "Plan: pick up the red mug; place it on the plate."
    )
    assert r.raw_text == raw


@pytest.mark.parametrize(
    "raw, steps",
    [
        (
            "**Objects:** bowl\n**Target:** bowl\n**Steps:** grasp bowl; lift bowl",
            ["grasp bowl", "lift bowl"],
        ),
        ("objects: bowl\ntarget: the bowl.\nsteps: - grasp\n- lift\n- place", ["grasp", "lift", "place"]),
        ("Objects: bowl\nTarget: bowl\nSteps: 1. grasp 2. lift 3) place", ["grasp", "lift", "place"]),
        ("Objects: bowl\nTarget: bowl\nPlan: grasp", ["grasp"]),
    ],
)
def test_format_variants(raw, steps):
    r = parse_think_output(raw, "task")
    assert r.parsed, r.parse_error
    assert r.steps == steps and r.target in ("bowl", "the bowl")


def test_first_occurrence_wins_when_the_model_repeats_itself():
    raw = "Objects: cup\nTarget: cup\nSteps: grasp\nObjects: something else\nTarget: x\nSteps: y"
    r = parse_think_output(raw, "t")
    assert (r.objects, r.target, r.steps) == ("cup", "cup", ["grasp"])


@pytest.mark.parametrize(
    "raw, problem",
    [
        ("Objects: bowl\nTarget: bowl", "missing or empty Steps"),
        ("Objects: bowl\nTarget:\nSteps: grasp", "missing or empty Target"),
        ("Steps: 1. grasp 2. lift", "missing or empty Objects, Target"),
        ("Objects: bowl\nTarget: bowl\nSteps:", "missing or empty Steps"),
    ],
)
def test_partial_generations_are_parse_failures(raw, problem):
    r = parse_think_output(raw, "t")
    assert not r.parsed and r.parse_error == problem
    assert r.enriched_instruction == "" and r.raw_text == raw


@pytest.mark.parametrize(
    "raw", ["", "asdkj 2392 ;;;", "\x00\ufffd\ufffd", "Objects Target Steps", "::::\n\n"]
)
def test_garbage_is_a_parse_failure_not_an_exception(raw):
    r = parse_think_output(raw, "t")
    assert not r.parsed and r.parse_error and r.raw_text == raw


def test_non_string_input_does_not_raise():
    r = parse_think_output(None, "t")  # type: ignore[arg-type]
    assert not r.parsed and r.raw_text == ""
