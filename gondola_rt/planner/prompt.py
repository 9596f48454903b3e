"""The planner's prompt, as the paper writes it (section 3.1), and the chat template around it.

Shared by the runtime planner and the export side's torch reference, so both feed the model the
same text. The chat template comes from the bundle (the checkpoint's own), never from here.
"""

from __future__ import annotations

from typing import Sequence

from gondola_rt.errors import PlannerError
from gondola_rt.bundle.schema import ChatTemplate

IMG_START = "<img>"
IMG_END = "</img>"
IMG_CONTEXT = "<IMG_CONTEXT>"

SYSTEM_TEXT = (
    "You are a skilled assistant for robot task planning in tabletop environments. "
    "You can perform the following actions: {actions}."
)
TASK_TEXT = "Task: {task}."
HISTORY_TEXT = "You have completed the following action plans: {history}."
REQUEST_TEXT = "Please generate the next action plan."


def action_list(actions: Sequence[str]) -> str:
    """`grasp, push down, and release` (the paper's wording)."""
    names = [a for a in actions]
    if not names:
        raise PlannerError("the action vocabulary is empty")
    if len(names) == 1:
        return names[0]
    if len(names) == 2:
        return f"{names[0]} and {names[1]}"
    return ", ".join(names[:-1]) + ", and " + names[-1]


def image_slots(num_views: int, num_image_tokens: int) -> str:
    """One `<img>` + `<IMG_CONTEXT>`*n + `</img>` block per view, each followed by a newline."""
    if num_views < 1:
        raise PlannerError(f"need at least one view for the prompt, got {num_views}")
    if num_image_tokens < 1:
        raise PlannerError(f"num_image_tokens must be >= 1, got {num_image_tokens}")
    block = IMG_START + IMG_CONTEXT * num_image_tokens + IMG_END + "\n"
    return block * num_views


def user_text(instruction: str, history: str, actions: Sequence[str]) -> str:
    """The text after the image slots: system text, task, history (when there is one), request."""
    task = instruction.strip().rstrip(".")
    if not task:
        raise PlannerError("the instruction is empty")
    parts = [SYSTEM_TEXT.format(actions=action_list(actions)), TASK_TEXT.format(task=task)]
    if history.strip():
        parts.append(HISTORY_TEXT.format(history=history.strip().rstrip(".")))
    parts.append(REQUEST_TEXT)
    return " ".join(parts)


def build_prompt(
    instruction: str,
    history: str,
    *,
    num_views: int,
    num_image_tokens: int,
    actions: Sequence[str],
    template: ChatTemplate,
) -> str:
    """The whole prompt text for one planning step (tokenise it as is, no extra special tokens)."""
    body = image_slots(num_views, num_image_tokens) + user_text(instruction, history, actions)
    return template.wrap(body)
