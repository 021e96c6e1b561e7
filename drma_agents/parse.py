"""Reading LLM replies: a tolerant parser and the JSON schema the replies must follow.

The reply format (prompt element 4)::

    {"message": "<words to the other agent>",
     "next": "continue" | "summarize",          # hand over, or ask the other to give the plan
     "plan": {"round": <n>, "left_arm": "<action>", "right_arm": "<action>"}}   # when giving the plan

The parser accepts what models actually write around that: code fences, prose before or
after the object, key case and spacing ("Left Arm"), and, without any JSON, plain lines such
as ``left_arm: Grasp bottle_1``. It never raises on any input except :class:`FormatError`,
whose message is the sentence fed back to the agents; names of objects and locations are
not checked here (that is task–capability validation).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Any

from .llm import writable
from .skills import SKILL_SYNTAX, ActionSyntaxError, StepPlan, clip, parse_action

MAX_REPLY_CHARS = 20_000  # longer replies are refused unread (a 1 MB reply is garbage or an attack)
NEXT_WORDS = ("continue", "summarize")
MAX_MESSAGE_CHARS = 300  # a dialogue message is a few sentences; longer ones are clipped


class FormatError(ValueError):
    """The reply does not follow the format; ``str(err)`` is the feedback sentence."""


@dataclass(frozen=True)
class Turn:
    """One parsed dialogue message."""

    message: str
    next: str  # "continue" or "summarize"
    plan: dict[str, Any] | None  # raw plan fields, parsed by :func:`parse_plan`


def _norm_key(k: Any) -> str:
    return re.sub(r"[\s\-]+", "_", str(k).strip().lower())


def extract_json(text: str) -> dict[str, Any] | None:
    """The first JSON object in ``text`` (fences and surrounding prose ignored), or None."""
    decoder = json.JSONDecoder()
    for i, m in enumerate(re.finditer(r"\{", text)):
        if i >= 200:  # bounded work on hostile input
            break
        try:
            obj, _ = decoder.raw_decode(text, m.start())
        except (json.JSONDecodeError, RecursionError):
            continue
        if isinstance(obj, dict):
            return obj
    return None


def repair_truncated(text: str) -> dict[str, Any] | None:
    """A JSON object cut off by the token limit, closed: the open string and brackets are
    terminated in order. Only the text that was written is kept; nothing is invented."""
    start = text.find("{")
    if start < 0:
        return None
    stack: list[str] = []
    in_str = esc = False
    for ch in text[start:]:
        if in_str:
            if esc:
                esc = False
            elif ch == "\\":
                esc = True
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch in "{[":
            stack.append("}" if ch == "{" else "]")
        elif ch in "}]":
            if not stack or stack.pop() != ch:
                return None
            if not stack:
                return None  # a complete object exists; extract_json would have found it
    body = text[start:].rstrip()
    if esc:
        body = body[:-1]
    tail = '"' if in_str else ""
    for candidate in (body + tail, (body + tail).rstrip(",: ")):
        try:
            obj = json.loads(candidate + "".join(reversed(stack)))
        except json.JSONDecodeError:
            continue
        return obj if isinstance(obj, dict) else None
    return None


_LINE_RE = re.compile(r"^\W*(left[\s_]*arm|right[\s_]*arm|round|next|message)\W*[:=]\s*(.+?)\s*$", re.IGNORECASE | re.MULTILINE)


def _from_lines(text: str) -> dict[str, Any]:
    fields: dict[str, Any] = {}
    for m in _LINE_RE.finditer(text):
        fields.setdefault(_norm_key(m.group(1)), m.group(2).strip().strip('",'))
    if "left_arm" in fields or "right_arm" in fields:
        plan = {k: fields.pop(k) for k in ("left_arm", "right_arm", "round") if k in fields}
        fields["plan"] = plan
    return fields


def parse_turn(text: Any) -> Turn:
    """Parse one dialogue reply (any input; raises only :class:`FormatError`)."""
    if not isinstance(text, str):
        raise FormatError("the reply was not text")
    if len(text) > MAX_REPLY_CHARS:
        raise FormatError(f"the reply was {len(text)} characters long; answer with one short JSON object (at most {MAX_REPLY_CHARS} characters)")
    if not text.strip():
        raise FormatError("the reply was empty; answer with one JSON object")
    # An object cut off by the token limit first (else its inner plan object would be taken
    # for the whole reply), then the first complete object anywhere.
    obj = repair_truncated(text)
    if obj is None:
        obj = extract_json(text)
    fields = {_norm_key(k): v for k, v in obj.items()} if obj is not None else _from_lines(text)
    if not fields:
        raise FormatError(f"the reply '{clip(text)}' holds no JSON object with the keys message, next and plan")
    plan = fields.get("plan")
    if plan is None and ("left_arm" in fields or "right_arm" in fields):  # plan keys written at top level
        plan = {k: fields[k] for k in ("left_arm", "right_arm", "round") if k in fields}
    if plan is not None and not isinstance(plan, dict):
        if isinstance(plan, str) and plan.strip():
            plan = _from_lines(plan).get("plan") or {}
        else:
            plan = None if plan in ("", [], None) else {}
    nxt = _norm_key(fields.get("next", "continue"))
    nxt = "summarize" if nxt.startswith("summar") else "continue"
    message = fields.get("message", "")
    message = message if isinstance(message, str) else json.dumps(message)
    message = message if len(message) <= MAX_MESSAGE_CHARS else message[: MAX_MESSAGE_CHARS - 1] + "…"
    # JSON escapes can decode to lone surrogates; what is echoed or printed must be UTF-8.
    plan = {_norm_key(k): writable(v) if isinstance(v, str) else v for k, v in plan.items()} if plan else plan
    return Turn(message=writable(message), next=nxt, plan=plan)


def parse_plan(plan: dict[str, Any] | None, round_no: int) -> StepPlan:
    """The step plan in ``plan`` (fields of a parsed turn) for round ``round_no``.

    Format rules (paper: keywords, one action per arm, this round): both ``left_arm`` and
    ``right_arm`` present, each exactly one of the five skills, and ``round`` equal to the
    current round.
    """
    if not plan:
        raise FormatError(
            f'the reply gives no plan; the last speaker must write "plan": {{"round": {round_no}, "left_arm": "<action>", "right_arm": "<action>"}}'
        )
    missing = [k for k in ("left_arm", "right_arm") if k not in plan]
    if missing:
        raise FormatError(f"the plan has no {' and no '.join(missing)} action; it needs exactly one action for each arm")
    if "round" not in plan:
        raise FormatError(f'the plan has no "round"; write "round": {round_no}')
    try:
        r_float = float(str(plan["round"]).strip())
        if not r_float.is_integer():
            raise ValueError
        r = int(r_float)
    except (ValueError, OverflowError):
        raise FormatError(f"the plan's round '{clip(str(plan['round']))}' is not a number; this is round {round_no}") from None
    if r != round_no:
        raise FormatError(f"the plan is for round {r}, but this is round {round_no}")
    acts = {}
    for key in ("left_arm", "right_arm"):
        value = plan[key]
        if isinstance(value, list):
            if len(value) != 1:
                raise FormatError(f"{key} has {len(value)} actions; give exactly one action per arm per round")
            value = value[0]
        try:
            acts[key] = parse_action(value)
        except ActionSyntaxError as exc:
            raise FormatError(f"{key}: {exc}") from None
    return StepPlan(acts["left_arm"], acts["right_arm"])


# --------------------------------------------------------------------------- canonical replies
PLAN_MESSAGE = "agreed"  # message of a plan reply written by code (training labels, scored decoding)


def plan_text(round_no: int, step: StepPlan) -> str:
    """A plan reply in the schema's order (plan first), as the training labels and the
    scored decoding write it."""
    return json.dumps({"plan": {"round": round_no, "left_arm": str(step.left), "right_arm": str(step.right)}, "message": PLAN_MESSAGE})


def proposal_text(step: StepPlan) -> str:
    """A dialogue turn that proposes ``step`` and asks the other agent to give the plan."""
    return json.dumps({"message": f"I propose {step}.", "next": "summarize"})


# --------------------------------------------------------------------------- schema
def action_schema(allowed: list[str] | None) -> dict[str, Any]:
    """Schema of one action: any string (the paper's free choice) or, with feasibility
    masking, one of ``allowed``."""
    if allowed is not None:
        return {"type": "string", "enum": list(allowed)}
    return {"type": "string"}


def turn_schema(round_no: int, final: bool, left: list[str] | None = None, right: list[str] | None = None) -> dict[str, Any]:
    """JSON schema of a dialogue reply. ``final``: the plan is required (the last speaker).
    ``left``/``right``: admissible actions for each arm (feasibility masking) or None."""
    plan = {
        "type": "object",
        "properties": {"round": {"type": "integer", "enum": [round_no]}, "left_arm": action_schema(left), "right_arm": action_schema(right)},
        "required": ["round", "left_arm", "right_arm"],
    }
    # No maxLength: llama.cpp expands it into one nested rule per character, deeper than its
    # grammar parser accepts (0.3.38 refuses > 256 levels). parse_turn enforces the length.
    message = {"type": "string"}
    props: dict[str, Any] = {"message": message, "next": {"type": "string", "enum": list(NEXT_WORDS)}}
    required = ["message", "next"]
    if final:  # the plan first: it is what the turn is for, and a long message cannot cut it off
        props = {"plan": plan, "message": message}
        required = ["plan", "message"]
    return {"type": "object", "properties": props, "required": required}


def plan_schema(round_no: int, left: list[str] | None = None, right: list[str] | None = None) -> dict[str, Any]:
    """Schema of the single agent's reply: a message and the plan."""
    return turn_schema(round_no, True, left, right)


__all__ = ["FormatError", "Turn", "parse_turn", "parse_plan", "turn_schema", "plan_schema", "extract_json", "SKILL_SYNTAX", "plan_text", "proposal_text"]
