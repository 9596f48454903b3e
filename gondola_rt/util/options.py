"""Option values that several commands and the evaluation suite read the same way."""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from gondola_rt.errors import BundleError, OptionError
from gondola_rt.util.suggest import did_you_mean

AC_CHOICES = (1, 5)


def split_values(values: Sequence[str] | None) -> list[str]:
    """A repeatable option's values, each also comma-separated: ["1,5", "2"] -> ["1", "5", "2"]."""
    return [p.strip() for v in values or () for p in v.split(",") if p.strip()]


def action_chunks(values: Sequence[str] | None) -> list[int]:
    """--ac's values as action chunks, in order, without repeats; ValueError naming a bad one."""
    out: list[int] = []
    for v in split_values(values):
        if not v.isdigit() or int(v) not in AC_CHOICES:
            raise OptionError(f"--ac {v!r}: the action chunk is 1 (re-plan after every key pose) or 5")
        if int(v) not in out:
            out.append(int(v))
    return out


# the model a planner / policy option names when it is not a bundle directory
BUILTIN_MODELS = {"planner": "oracle", "policy": "geometric"}


def model_option(role: str, value: str, where: str, error: type[ValueError], not_a_dir: str = "") -> str:
    """A --planner / --policy value (`role`): the built-in model's name, or a model bundle directory
    holding that model, its manifest checked here (its files when it loads). A bad value is `error`
    naming `where`; `not_a_dir` replaces the default reason when `value` is not a directory."""
    builtin = BUILTIN_MODELS[role]
    if value == builtin:
        return value
    if not Path(value).is_dir():
        raise error(f"{where} {value!r}: " + (not_a_dir or f"neither {builtin!r} nor a model bundle directory"
                                                          f"{did_you_mean(value, [builtin])}"))
    try:
        if role == "planner":
            from gondola_rt.bundle import read_manifest

            read_manifest(value)
        else:
            from gondola_rt.policy.lotus import PolicyBundle

            PolicyBundle.read(value)
    except BundleError as e:
        raise error(f"{where} {value!r}: {e}") from None
    return str(Path(value))
