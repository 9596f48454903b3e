import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from gondola_rt.interfaces import Plan
from gondola_rt.loop.plan_text import (
    ACTIONS,
    ParsedPlan,
    PlanParseError,
    format_history,
    format_plan,
    history_text,
    parse_history,
    parse_plan,
)

# --- the paper's form ----------------------------------------------------------------------


def test_paper_example_parses():
    # gondola_paper.tex section 3.1, with Sa2VA's [SEG] for the paper's <seg>
    p = parse_plan("Move the grasped object to <p> lamp </p>[SEG].")
    assert p == ParsedPlan("move grasped object", None, "lamp", 1)
    assert p.seg_labels == (3,)


@pytest.mark.parametrize(
    "action,obj,loc,text,hist",
    [
        ("grasp", "red cube", None, "Grasp the <p> red cube </p>[SEG].", "grasp the red cube"),
        ("move grasped object", None, "blue bowl", "Move the grasped object to <p> blue bowl </p>[SEG].",
         "move the grasped object to blue bowl"),
        ("move grasped object up", None, None, "Move the grasped object up.", "move the grasped object up"),
        ("move grasped object out", None, None, "Move the grasped object out.", "move the grasped object out"),
        ("rotate grasped object", None, None, "Rotate the grasped object.", "rotate the grasped object"),
        ("push down", "red button", None, "Push down the <p> red button </p>[SEG].", "push down the red button"),
        ("push forward", "yellow block", "green target",
         "Push forward the <p> yellow block </p>[SEG] to <p> green target </p>[SEG].",
         "push forward the yellow block to green target"),
        ("release", None, None, "Release.", "release"),
    ],
)
def test_format_and_history_forms(action, obj, loc, text, hist):
    assert format_plan(action, obj, loc) == text
    assert history_text(action, obj, loc) == hist
    assert "<p>" not in hist and "[SEG]" not in hist
    assert parse_plan(text) == ParsedPlan(action, obj, loc, (obj is not None) + (loc is not None))


def test_roles_in_seg_order():
    assert parse_plan(format_plan("push forward", "a", "b")).seg_labels == (2, 3)
    assert parse_plan(format_plan("grasp", "a")).seg_labels == (2,)
    assert parse_plan(format_plan("push down", "a")).seg_labels == (2,)
    assert parse_plan("Release.").seg_labels == ()


@pytest.mark.parametrize(
    "text,expected",
    [
        ("grasp <p> red cube </p>[SEG].", ("grasp", "red cube", None)),  # the plan-text contract's form (docs/architecture.md), no article
        ("move grasped object to <p> blue bowl </p>[SEG].", ("move grasped object", None, "blue bowl")),
        ("GRASP THE <p>Red Cube</p>[SEG]", ("grasp", "Red Cube", None)),  # keyword case, no period
        ("  Move the grasped object   to<p>lamp</p> [SEG] . ", ("move grasped object", None, "lamp")),
        ("Move the grasped object <p> lamp </p>[SEG].", ("move grasped object", None, "lamp")),  # "to" omitted
        ("Push forward <p> block </p>[SEG] to the <p> green target </p>[SEG].", ("push forward", "block", "green target")),
        ("move grasped object to <p> up </p>[SEG].", ("move grasped object", None, "up")),  # a phrase, not the action
        ("Move grasped object down", ("move grasped object down", None, None)),
        ("Grasp the <p> the rose light bulb, please </p>[SEG].", ("grasp", "the rose light bulb, please", None)),
    ],
)
def test_lenient_variants(text, expected):
    p = parse_plan(text)
    assert (p.action, p.object_phrase, p.location_phrase) == expected


# --- errors ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "text,fragment,pos",
    [
        ("Grasp the <p> red cube </p>.", "phrase 'red cube' is not followed by [SEG]", 27),
        ("Pick up the <p> cube </p>[SEG].", "unknown action 'pick up the'", 0),
        ("Grasp <p> a <p> b </p>[SEG].", "nested <p> (the <p> at column 6 is still open)", 12),
        ("Grasp <p> red cube [SEG].", "[SEG] inside an open phrase", 19),
        ("Grasp the <p> red cube", "<p> is never closed by </p>", 10),
        ("Grasp the red cube </p>[SEG].", "</p> without an opening <p>", 19),
        ("Grasp <p>   </p>[SEG].", "empty phrase", 6),
        ("Grasp the <p> cube </p>[SEG]. Then release.", "trailing text 'Then release.'", 30),
        ("Grasp the <p> cube </p>[SEG] <p> bowl </p>[SEG].", "extra phrase", 29),
        ("Release the <p> cube </p>[SEG].", "trailing text", 8),
        ("Grasp.", "'grasp' needs an object phrase", 5),
        ("Move the grasped object.", "needs a location phrase <p> … </p>[SEG] (or up, down, out)", 23),
        ("Push forward the <p> block </p>[SEG].", "'push forward' needs a location phrase", 36),
        ("Grasp [SEG] the cube.", "[SEG] does not follow a phrase", 6),
        ("Grasp the <p> cube </p>[SEG][SEG].", "[SEG] does not follow a phrase", 28),
        ("<p> cube </p>[SEG]", "plan starts with phrase 'cube' instead of an action", 0),
        ("   ", "empty plan text", None),
    ],
)
def test_errors_are_precise(text, fragment, pos):
    with pytest.raises(PlanParseError) as ei:
        parse_plan(text)
    assert fragment in str(ei.value)
    assert ei.value.pos == pos
    assert ei.value.text == text


def test_error_is_a_value_error_and_names_the_plan():
    with pytest.raises(ValueError, match=r"in plan 'Fly\.'"):
        parse_plan("Fly.")


def test_custom_seg_token():
    p = parse_plan("Move the grasped object to <p> lamp </p><seg>.", seg_token="<seg>")
    assert p.location_phrase == "lamp"
    with pytest.raises(PlanParseError, match="not followed by"):
        parse_plan("Move the grasped object to <p> lamp </p><seg>.")


@pytest.mark.parametrize(
    "args,fragment",
    [
        (("fly", None, None), "unknown action 'fly'"),
        (("grasp", None, None), "'grasp' needs a non-empty object phrase"),
        (("grasp", "  ", None), "'grasp' needs a non-empty object phrase"),
        (("grasp", "cube", "bowl"), "'grasp' takes no location phrase"),
        (("release", "cube", None), "'release' takes no object phrase"),
        (("push forward", "cube", None), "needs a non-empty location phrase"),
        (("grasp", "red [SEG] cube", None), "contains the token [SEG]"),
        (("grasp", "<p> cube", None), "contains the token <p>"),
    ],
)
def test_format_refuses_bad_slots(args, fragment):
    with pytest.raises(PlanParseError) as ei:
        format_plan(*args)
    assert fragment in str(ei.value)


# --- round trips -------------------------------------------------------------------------------

_TOKENS = ("<p>", "</p>", "[SEG]")
phrases = st.text(
    alphabet=st.sampled_from(list("abcXYZ019 -',.<>/[]SEGp\t")), min_size=1, max_size=24
).filter(lambda s: s.strip() and not any(t in s for t in _TOKENS))


@st.composite
def plans(draw, phrase=phrases):
    action = draw(st.sampled_from(sorted(ACTIONS)))
    want_obj, want_loc = ACTIONS[action]
    return action, draw(phrase) if want_obj else None, draw(phrase) if want_loc else None


@settings(max_examples=300, deadline=None)
@given(plans())
def test_format_parse_round_trip(p):
    action, obj, loc = p
    text = format_plan(action, obj, loc)
    parsed = parse_plan(text)
    assert parsed.action == action
    assert parsed.object_phrase == (obj.strip() if obj is not None else None)
    assert parsed.location_phrase == (loc.strip() if loc is not None else None)
    assert parsed.seg_count == text.count("[SEG]") == (obj is not None) + (loc is not None)
    assert parse_plan(parsed.text()) == parsed  # idempotent


@settings(max_examples=150, deadline=None)
@given(plans(), st.sampled_from([str.lower, str.upper]))
def test_keyword_case_does_not_matter(p, case):
    action, obj, loc = p
    # Case the words only: the special tokens are exact (single tokenizer ids).
    text = case(format_plan(action, "@1" if obj else None, "@2" if loc else None))
    for tok in _TOKENS:
        text = text.replace(case(tok), tok)
    text = text.replace("@1", obj or "").replace("@2", loc or "")
    parsed = parse_plan(text)
    assert (parsed.action, parsed.object_phrase) == (action, obj.strip() if obj is not None else None)


@settings(max_examples=150, deadline=None)
@given(plans(), st.sampled_from([" and more", " [SEG]", " <p> x </p>[SEG]", ". Grasp"]))
def test_anything_after_a_plan_is_refused(p, tail):
    with pytest.raises(PlanParseError):
        parse_plan(format_plan(*p) + tail)


_WORDS = ["red", "cube", "rose", "light", "bulb", "top", "of", "the", "drawer", "a", "2nd", "blue"]
plain_phrases = st.lists(st.sampled_from(_WORDS), min_size=1, max_size=4).map(" ".join)


@settings(max_examples=200, deadline=None)
@given(st.lists(plans(plain_phrases), max_size=5))
def test_history_round_trip(items):
    text = format_history(Plan(a, o, l, format_plan(a, o, l)) for a, o, l in items)
    assert "<p>" not in text and "[SEG]" not in text
    back = parse_history(text)
    assert [(b.action, b.object_phrase, b.location_phrase) for b in back] == items
    assert parse_history(text + ".") == back  # the prompt's closing period


def test_history_paper_example_and_plan_method():
    assert parse_history("grasp the rose light bulb.") == [ParsedPlan("grasp", "rose light bulb", None, 0)]
    plan = Plan("move grasped object", None, "lamp", format_plan("move grasped object", None, "lamp"))
    assert plan.history_text() == "move the grasped object to lamp"
    assert parse_history("") == []
    with pytest.raises(PlanParseError, match="unknown action"):
        parse_history("grasp the cube, push sideways the cube")
