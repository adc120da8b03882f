"""The Think prompt of paper Fig. 2 and the parsing of its answer into the enriched instruction.

Parsing never raises: a generation that does not follow the Objects / Target / Steps format comes back as
``parsed=False`` with the raw text and a ``parse_error`` saying what was missing; the caller decides (the router
resolves an unparsed Think to Abstain).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

THINK_PROMPT = (
    "You are the reasoning module of a robot.\n"
    'The task is: "{instruction}"\n'
    "Look at the image and answer in this format:\n"
    "Objects: <[color, type] of relevant objects>\n"
    "Target: <the object the task refers to>\n"
    "Steps: <list of task subgoals>\n"
    "Be concrete and brief. Do not add anything else."
)
ENRICHED_TEMPLATE = "{instruction}. Objects: {objects}. Target: {target}. Plan: {subgoals}."

_LABELS = ("objects", "target", "steps")
# A label at the start of a line (optionally bulleted or bold, as chat models like to write), then its value.
_LABEL_RE = re.compile(r"(?im)^[ \t>*_#\-]*(objects|target|steps|plan)[ \t*_]*[:：][ \t*_]*")
_ITEM_SPLIT_RE = re.compile(r"(?:^|\s|;)(?:\d+[.)]|[-*•])\s+|\n+|;\s*")


def think_prompt(instruction: str) -> str:
    return THINK_PROMPT.format(instruction=instruction.strip())


@dataclass
class ThinkResult:
    parsed: bool
    raw_text: str
    objects: str = ""
    target: str = ""
    steps: list[str] = field(default_factory=list)
    enriched_instruction: str = ""
    parse_error: str = ""
    z_text: np.ndarray | None = None  # (1, D_t) embedding of enriched_instruction when parsed


def _clean(text: str) -> str:
    text = " ".join(text.replace("\r", " ").split())
    return text.strip(" \t.;,*_\"'")


def _split_steps(text: str) -> list[str]:
    items = [_clean(part) for part in _ITEM_SPLIT_RE.split(text.strip())]
    return [item for item in items if item]


def parse_think_output(raw_text: str, instruction: str) -> ThinkResult:
    """Objects / Target / Steps out of a generation; ``parsed`` False (never an exception) when any is missing."""
    text = raw_text if isinstance(raw_text, str) else ""
    sections: dict[str, str] = {}
    matches = list(_LABEL_RE.finditer(text))
    for i, match in enumerate(matches):
        label = match.group(1).lower()
        label = "steps" if label == "plan" else label
        end = matches[i + 1].start() if i + 1 < len(matches) else len(text)
        if label not in sections:  # the first occurrence wins; models sometimes repeat the format
            sections[label] = text[match.end() : end]
    objects = _clean(sections.get("objects", ""))
    target = _clean(sections.get("target", ""))
    steps = _split_steps(sections.get("steps", ""))
    missing = [
        name for name, value in (("Objects", objects), ("Target", target), ("Steps", steps)) if not value
    ]
    if missing:
        problem = (
            "no Objects/Target/Steps fields found"
            if len(missing) == 3
            else f"missing or empty {', '.join(missing)}"
        )
        return ThinkResult(
            parsed=False, raw_text=text, objects=objects, target=target, steps=steps, parse_error=problem
        )
    enriched = ENRICHED_TEMPLATE.format(
        instruction=instruction.strip().rstrip("."), objects=objects, target=target, subgoals="; ".join(steps)
    )
    return ThinkResult(
        parsed=True, raw_text=text, objects=objects, target=target, steps=steps, enriched_instruction=enriched
    )
