"""The controls check after the instructions (``[attention] comprehension_tries``,
docs/study-config.md): three questions about the keys and the cells, graded here so that
the page never holds the answers. No web code."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from pydantic import BaseModel

__all__ = ["QUESTIONS", "Graded", "Question", "grade"]


class Question(BaseModel):
    """One question as the page shows it: its choices, in order (answered by index)."""

    id: str
    prompt: str
    choices: list[str]


# (question, the index of the right choice): the instructions' own words
_KEY: tuple[tuple[Question, int], ...] = (
    (
        Question(
            id="lying",
            prompt="The robot is lying flat (horizontal mode). Which keys move it?",
            choices=[
                "\u2190 and \u2192 (left and right)",
                "\u2191 and \u2193 (up and down)",
                "Space",
            ],
        ),
        0,
    ),
    (
        Question(
            id="space",
            prompt="What does Space do?",
            choices=[
                "It moves the robot one cell",
                "It rotates the robot, switching its mode",
                "It ends the trial",
            ],
        ),
        1,
    ),
    (
        Question(
            id="slow",
            prompt="Which cells take longer to cross?",
            choices=["White cells", "Green striped cells", "Blue cells"],
        ),
        1,
    ),
)
QUESTIONS: tuple[Question, ...] = tuple(q for q, _ in _KEY)


@dataclass(frozen=True)
class Graded:
    passed: bool
    wrong: list[str]  # the ids of the questions answered wrongly or not at all


def grade(answers: Mapping[str, int]) -> Graded:
    """Grade an attempt; ValueError names an unknown question or a choice out of range."""
    ids = [q.id for q in QUESTIONS]
    unknown = sorted(set(answers) - set(ids))
    if unknown:
        raise ValueError(f"unknown questions {unknown}; valid: {ids}")
    for q in QUESTIONS:
        value = answers.get(q.id)
        if value is not None and not 0 <= value < len(q.choices):
            raise ValueError(f"{q.id}: a choice from 0 to {len(q.choices) - 1}, got {value}")
    wrong = [q.id for q, right in _KEY if answers.get(q.id) != right]
    return Graded(passed=not wrong, wrong=wrong)
