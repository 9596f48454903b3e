"""The limits on the counts a user gives (threads, worker processes): one rule for the command
line, `FusionParams` and the environment, so that a typo such as 2000 is an error naming the
option, not 2000 spinning threads.

A count is at most 4x the cores this process may run on, and never more than 256.
"""

from __future__ import annotations

import os
from typing import Mapping

from gondola_rt.errors import OptionError

PER_CORE = 4
HARD_MAX = 256


def cores() -> int:
    """The cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):  # macOS, Windows
        return os.cpu_count() or 1


def max_count() -> int:
    return min(HARD_MAX, PER_CORE * cores())


def _limit_text() -> str:
    return f"{max_count()} (4x this machine's {cores()} cores, at most {HARD_MAX})"


def problem(value: object, *, zero: str | None = None) -> str | None:
    """What is wrong with `value` as a count in 1..max_count() (0 too when `zero` says what 0
    means, e.g. "all cores"), or None when it is fine."""
    allowed = f"0 ({zero}) or 1..{_limit_text()}" if zero else f"1..{_limit_text()}"
    if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
        return f"expected {allowed}, got {value!r}"
    try:
        n = int(value)  # type: ignore[call-overload]
    except (TypeError, ValueError):
        return f"expected {allowed}, got {value!r}"
    if n < (0 if zero else 1) or n > max_count():
        return f"expected {allowed}, got {n}"
    return None


def check_count(name: str, value: object, *, zero: str | None = None,
                error: type[ValueError] = OptionError) -> int:
    """`value` as an int (see `problem`); `error` (a ValueError) naming `name` (an option, a field
    or an environment variable) when it is not a count."""
    why = problem(value, zero=zero)
    if why is not None:
        raise error(f"{name}: {why}")
    return int(value)  # type: ignore[call-overload]


# environment variables that set a thread count of a library gondola-rt runs (0 = its default)
COUNT_ENV = {"RAYON_NUM_THREADS": "the Rust core's default"}


def env_problems(env: Mapping[str, str] | None = None) -> list[str]:
    """One message per count variable in `env` (default os.environ) that is set but not a count."""
    env = os.environ if env is None else env
    out = []
    for name, zero in COUNT_ENV.items():
        raw = env.get(name, "").strip()
        if raw:
            why = problem(raw, zero=zero)
            if why is not None:
                out.append(f"environment variable {name}={raw}: {why}; unset it or give a count")
    return out
