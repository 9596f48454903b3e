"""The plan grammar: what the planner writes, what the loop parses, what goes back as history.

Form (the paper, section 3.1: ``Move the grasped object to <p> lamp </p><seg>.``; the token that
the paper typesets as ``<seg>`` is Sa2VA's ``[SEG]``). One sentence, capitalised, ending with a
period; each grounded phrase is ``<p> phrase </p>[SEG]``; a location is introduced by ``to``::

    Grasp the <p> red cube </p>[SEG].
    Move the grasped object to <p> blue bowl </p>[SEG].
    Move the grasped object up.                      (also down, out)
    Rotate the grasped object.
    Push down the <p> red button </p>[SEG].
    Push forward the <p> yellow block </p>[SEG] to <p> green target </p>[SEG].
    Release.

History (the paper's prompt: "You have completed the following action plans: grasp the rose
light bulb."): the same sentence in lower case, without ``<p>``, ``</p>``, ``[SEG]`` and the final
period; several plans are joined with ", ". The planner puts the sentence around it.

The parser is lenient where a model's output may vary without changing meaning (case of the
keywords, "the" before ``grasped object`` and before a phrase, "to" before a location, spaces,
the final period) and strict on structure (phrases, [SEG], trailing text).
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Iterable, Sequence

from gondola_rt.errors import PlannerError
from gondola_rt.labels import Label

SEG_TOKEN = "[SEG]"
P_OPEN = "<p>"
P_CLOSE = "</p>"

# action -> (takes an object phrase, takes a location phrase). All slots are required.
ACTIONS: dict[str, tuple[bool, bool]] = {
    "grasp": (True, False),
    "move grasped object": (False, True),
    "move grasped object up": (False, False),
    "move grasped object down": (False, False),
    "move grasped object out": (False, False),
    "rotate grasped object": (False, False),
    "push down": (True, False),
    "push forward": (True, True),
    "release": (False, False),
}

# Action words as written in a sentence; "the?" is an optional article.
_HEADS: dict[str, tuple[str, ...]] = {
    "grasp": ("grasp",),
    "move grasped object": ("move", "the?", "grasped", "object"),
    "move grasped object up": ("move", "the?", "grasped", "object", "up"),
    "move grasped object down": ("move", "the?", "grasped", "object", "down"),
    "move grasped object out": ("move", "the?", "grasped", "object", "out"),
    "rotate grasped object": ("rotate", "the?", "grasped", "object"),
    "push down": ("push", "down"),
    "push forward": ("push", "forward"),
    "release": ("release",),
}
_SPECIAL = (P_OPEN, P_CLOSE)


class PlanParseError(PlannerError):
    """A plan text that does not follow the grammar; `pos` is the 0-based column (or None)."""

    def __init__(self, message: str, text: str, pos: int | None = None) -> None:
        where = f" at column {pos}" if pos is not None else ""
        super().__init__(f"{message}{where} in plan {text!r}")
        self.reason = message
        self.text = text
        self.pos = pos


@dataclass(frozen=True)
class ParsedPlan:
    action: str
    object_phrase: str | None
    location_phrase: str | None
    seg_count: int

    @property
    def seg_labels(self) -> tuple[int, ...]:
        """Point label of each [SEG] in text order (the order of the [SEG] hidden states)."""
        out: list[int] = []
        if self.object_phrase is not None:
            out.append(Label.OBJECT)
        if self.location_phrase is not None:
            out.append(Label.LOCATION)
        return tuple(out)

    def text(self) -> str:
        return format_plan(self.action, self.object_phrase, self.location_phrase)

    def history_text(self) -> str:
        return history_text(self.action, self.object_phrase, self.location_phrase)


# ----------------------------------------------------------------------------------------------
# formatting


def validate_slots(action: str, object_phrase: str | None, location_phrase: str | None) -> None:
    """Raise PlanParseError unless the action is known and its phrase slots are filled exactly."""
    text = f"{action!r}, object={object_phrase!r}, location={location_phrase!r}"
    if action not in ACTIONS:
        raise PlanParseError(f"unknown action {action!r} (known: {', '.join(ACTIONS)})", text)
    want_obj, want_loc = ACTIONS[action]
    for role, want, phrase in (("object", want_obj, object_phrase), ("location", want_loc, location_phrase)):
        if want and (phrase is None or not phrase.strip()):
            raise PlanParseError(f"{action!r} needs a non-empty {role} phrase", text)
        if not want and phrase is not None:
            raise PlanParseError(f"{action!r} takes no {role} phrase, got {phrase!r}", text)
        if phrase is not None:
            for tok in _SPECIAL + (SEG_TOKEN,):
                if tok in phrase:
                    raise PlanParseError(f"{role} phrase {phrase!r} contains the token {tok}", text)


def _sentence(action: str, obj: str | None, loc: str | None, grounded: bool, seg: str) -> str:
    def phrase(p: str) -> str:
        return f"{P_OPEN} {p.strip()} {P_CLOSE}{seg}" if grounded else p.strip()

    if action.startswith("move grasped object"):
        words = ["move the grasped object"] + action.split()[3:]
    elif action == "rotate grasped object":
        words = ["rotate the grasped object"]
    else:
        words = [action]
    if obj is not None:
        words += ["the", phrase(obj)]
    if loc is not None:
        words += ["to", phrase(loc)]
    return " ".join(words)


def format_plan(
    action: str,
    object_phrase: str | None = None,
    location_phrase: str | None = None,
    *,
    seg_token: str = SEG_TOKEN,
) -> str:
    """The planner's output form, e.g. ``Grasp the <p> red cube </p>[SEG].``"""
    validate_slots(action, object_phrase, location_phrase)
    s = _sentence(action, object_phrase, location_phrase, True, seg_token)
    return s[0].upper() + s[1:] + "."


def history_text(action: str, object_phrase: str | None = None, location_phrase: str | None = None) -> str:
    """One executed plan as plain prompt text, e.g. ``grasp the red cube``."""
    validate_slots(action, object_phrase, location_phrase)
    return _sentence(action, object_phrase, location_phrase, False, "")


def format_history(plans: Iterable[object]) -> str:
    """Executed plans (anything with action/object_phrase/location_phrase) joined with ", "."""
    return ", ".join(
        history_text(p.action, p.object_phrase, p.location_phrase)  # type: ignore[attr-defined]
        for p in plans
    )


# ----------------------------------------------------------------------------------------------
# parsing

_WORD_RE = re.compile(r"[A-Za-z]+|\.|[^\sA-Za-z.]+")


@dataclass(frozen=True)
class _Item:
    kind: str  # "word" | "phrase" | "period"
    value: str  # lower-cased word, or the phrase as written (stripped)
    pos: int


def _lex(text: str, seg: str) -> list[_Item]:
    """Words, periods and `<p> … </p>[SEG]` phrases, with structural checks on the delimiters."""
    items: list[_Item] = []
    token_re = re.compile("|".join(re.escape(t) for t in (P_OPEN, P_CLOSE, seg)))
    i = 0  # start of the text not yet lexed
    open_at: int | None = None  # column of the <p> of the phrase being read
    seg_due = False  # a phrase just closed; its [SEG] comes next
    for m in token_re.finditer(text):
        tok, start = m.group(0), m.start()
        if tok == P_OPEN:
            if open_at is not None:
                raise PlanParseError(f"nested {P_OPEN} (the {P_OPEN} at column {open_at} is still open)", text, start)
            _lex_words(text, i, start, items)
            open_at = start
        elif tok == P_CLOSE:
            if open_at is None:
                raise PlanParseError(f"{P_CLOSE} without an opening {P_OPEN}", text, start)
            phrase = text[open_at + len(P_OPEN) : start].strip()
            if not phrase:
                raise PlanParseError(f"empty phrase {P_OPEN} {P_CLOSE}", text, open_at)
            if not text[m.end() :].lstrip().startswith(seg):
                raise PlanParseError(f"phrase {phrase!r} is not followed by {seg}", text, m.end())
            items.append(_Item("phrase", phrase, open_at))
            open_at, seg_due, i = None, True, m.end()
        else:  # the [SEG] token
            if open_at is not None:
                raise PlanParseError(f"{seg} inside an open phrase (its {P_OPEN} is at column {open_at})", text, start)
            if not seg_due:
                raise PlanParseError(f"{seg} does not follow a phrase {P_OPEN} … {P_CLOSE}", text, start)
            seg_due, i = False, m.end()
    if open_at is not None:
        raise PlanParseError(f"{P_OPEN} is never closed by {P_CLOSE}", text, open_at)
    _lex_words(text, i, len(text), items)
    return items


def _lex_words(text: str, start: int, end: int, items: list[_Item]) -> None:
    for m in _WORD_RE.finditer(text, start, end):
        w = m.group(0)
        items.append(_Item("period" if w == "." else "word", w.lower(), m.start()))


def _match_head(head: tuple[str, ...], items: Sequence[_Item]) -> int | None:
    """Number of items the action words consume, or None when they do not match."""
    j = 0
    for h in head:
        optional = h.endswith("?")
        w = h.rstrip("?")
        if j < len(items) and items[j].kind == "word" and items[j].value == w:
            j += 1
        elif not optional:
            return None
    return j


def _describe(item: _Item | None) -> str:
    if item is None:
        return "the end of the plan"
    if item.kind == "phrase":
        return f"phrase {item.value!r}"
    if item.kind == "period":
        return "the final period"
    return repr(item.value)


def parse_plan(text: str, *, seg_token: str = SEG_TOKEN) -> ParsedPlan:
    """Parse one plan sentence; raise PlanParseError with the reason and column otherwise."""
    if not text or not text.strip():
        raise PlanParseError("empty plan text", text)
    items = _lex(text, seg_token)

    best = _longest_head(items)
    if best is None:
        lead = []
        for it in items:
            if it.kind != "word" or len(lead) == 4:
                break
            lead.append(it.value)
        known = ", ".join(ACTIONS)
        if not lead:
            raise PlanParseError(f"plan starts with {_describe(items[0])} instead of an action ({known})", text, items[0].pos)
        raise PlanParseError(f"unknown action {' '.join(lead)!r} (known: {known})", text, items[0].pos)
    j, action = best
    want_obj, want_loc = ACTIONS[action]

    def take_phrase(role: str, lead_words: tuple[str, ...]) -> str:
        nonlocal j
        for w in lead_words:  # optional connective words
            if j < len(items) and items[j].kind == "word" and items[j].value == w:
                j += 1
        it = items[j] if j < len(items) else None
        if it is None or it.kind != "phrase":
            alt = " (or up, down, out)" if action == "move grasped object" else ""
            raise PlanParseError(
                f"{action!r} needs {'an' if role == 'object' else 'a'} {role} phrase "
                f"{P_OPEN} … {P_CLOSE}{seg_token}{alt}, got {_describe(it)}",
                text,
                it.pos if it else len(text),
            )
        j += 1
        return it.value

    obj = take_phrase("object", ("the",)) if want_obj else None
    loc = take_phrase("location", ("to", "the")) if want_loc else None
    if j < len(items) and items[j].kind == "period":
        j += 1
    if j < len(items):
        it = items[j]
        what = "extra phrase" if it.kind == "phrase" else "trailing text"
        raise PlanParseError(f"{what} {text[it.pos:].strip()!r} after a complete {action!r} plan", text, it.pos)
    return ParsedPlan(action, obj, loc, (obj is not None) + (loc is not None))


# ----------------------------------------------------------------------------------------------
# history

_HISTORY_SPLIT = re.compile(r",\s+(?=(?:grasp|move|rotate|push|release)\b)", re.IGNORECASE)


def parse_history(text: str) -> list[ParsedPlan]:
    """Invert `format_history`. Plain text is ambiguous where a phrase itself contains ", <action
    word>" or (for push forward) " to "; the object then ends at the last " to "."""
    text = text.strip()
    if text.endswith("."):
        text = text[:-1].rstrip()
    if not text:
        return []
    out = []
    for part in _HISTORY_SPLIT.split(text):
        out.append(_parse_history_item(part.strip(), text))
    return out


def _longest_head(items: Sequence[_Item]) -> tuple[int, str] | None:
    """(items matched, action) of the longest action head that `items` start with, or None; the
    longest wins ("move grasped object up" over "move grasped object")."""
    best: tuple[int, str] | None = None
    for action, head in _HEADS.items():
        n = _match_head(head, items)
        if n is not None and (best is None or n > best[0]):
            best = (n, action)
    return best


def _parse_history_item(part: str, whole: str) -> ParsedPlan:
    words = part.split(" ")
    items = [_Item("word", w.lower(), 0) for w in words]
    best = _longest_head(items)
    if best is None:
        raise PlanParseError(f"unknown action in history item {part!r}", whole)
    n, action = best
    rest = " ".join(words[n:])
    want_obj, want_loc = ACTIONS[action]
    obj = loc = None
    if want_obj and want_loc:
        body = rest[4:] if rest.lower().startswith("the ") else rest
        k = body.rfind(" to ")
        if k <= 0:
            raise PlanParseError(f"history item {part!r} needs 'the <object> to <location>'", whole)
        obj, loc = body[:k], body[k + 4 :]
    elif want_obj:
        obj = rest[4:] if rest.lower().startswith("the ") else rest
    elif want_loc:
        if not rest.lower().startswith("to "):
            raise PlanParseError(f"history item {part!r} needs 'to <location>'", whole)
        loc = rest[3:]
    elif rest:
        raise PlanParseError(f"trailing text {rest!r} in history item {part!r}", whole)
    if (obj is not None and not obj.strip()) or (loc is not None and not loc.strip()):
        raise PlanParseError(f"empty phrase in history item {part!r}", whole)
    return ParsedPlan(action, obj, loc, 0)
