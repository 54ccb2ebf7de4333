"""The 10 context variables of SN26 (SN26_SPEC §D.1) and the paper's quantisation prompt (§D.2)."""

from __future__ import annotations

from socnav_stream.features.names import CONTEXT_VARIABLES  # defined with the 47 features (layer 0)

__all__ = ["CONTEXT_VARIABLES", "PROMPT_TEMPLATE", "QUERY_PHRASES", "prompt_for"]

QUERY_PHRASES: dict[str, str] = {
    "urgency": "the urgency of the task",
    "importance": "the importance of the task",
    "risk": "the risk involved in the task",
    "distance_from_human": "the distance the robot should keep to humans during the task",
    "distance_from_object": "the distance the robot should keep to objects during the task",
    "speed": "the speed with which the robot should move",
    "comfort": "the importance of comfort versus efficiency in the task",
    "bumping_human": "to what extent bumping into a human would be justified",
    "bumping_object": "to what extent bumping into an object would be justified",
    "predictability": "the importance of moving in a predictable way",
}

PROMPT_TEMPLATE = (
    "I will give a task description for a robot. I want you to reply with the percentile (a number from 0 to "
    "100) that corresponds to <VARIABLE> in comparison with that of other tasks you could imagine. I don't "
    "want an explanation, only the percentile. Take your time to think, but respond with a single integer "
    "from 0 to 100."
)


def prompt_for(variable: str) -> str:
    return PROMPT_TEMPLATE.replace("<VARIABLE>", QUERY_PHRASES[variable])
