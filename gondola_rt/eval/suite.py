"""The evaluation suite: what `gondola-rt eval` runs, from its options or a TOML file.

GemBench's protocol: every variation of every level, `episodes` episodes per variation for each
of several `seeds`, success reported per level as mean ± std over the seeds. Episode `i` of suite
seed `s` builds its scene from the scene seed `s * SEED_STRIDE + i` (`scene_seed`), so a unit's
outcome depends on nothing but the suite and its place in it: every backend gives the same one.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from gondola_rt.errors import EvalError, OptionError
from gondola_rt.sim.runner import EpisodeSpec
from gondola_rt.util.options import AC_CHOICES, model_option
from gondola_rt.util.suggest import did_you_mean

SEED_STRIDE = 100_000  # scene seeds of one suite seed: s*STRIDE .. s*STRIDE + episodes - 1
DEFAULT_EPISODES = 20  # GemBench: 20 episodes per variation and seed
DEFAULT_SEEDS = (0, 1, 2, 3, 4)  # GemBench: 5 seeds

# TOML key -> what it holds (also the keys the options override)
SUITE_KEYS = {
    "levels": "list of levels 1-4 (every task of each)",
    "tasks": "list of task names (gondola-rt --sim --list-tasks)",
    "episodes": f"episodes per task and seed, 1..{SEED_STRIDE}",
    "seeds": "list of suite seeds (integers >= 0)",
    "ac": "list of action chunks, 1 and/or 5",
    "cell": "a built-in cell name or a cell .json path",
    "cams": "the first N cameras of the cell",
    "planner": "'oracle' or a model bundle directory",
    "policy": "'geometric' or a model bundle directory with a policy graph",
    "device": "the ONNX Runtime execution provider of the bundles",
    "max_steps": "loop steps per episode before it counts as failed",
}


class SuiteError(EvalError, ValueError):
    """A suite that cannot be run; the message names the file or option, the field and what is allowed."""


@dataclass(frozen=True)
class Unit:
    """One episode of the suite: the unit of work."""

    spec: EpisodeSpec
    suite_seed: int
    episode: int  # index within (task, suite seed, AC)

    @property
    def key(self) -> tuple[str, int, int]:
        return (self.spec.task, self.spec.seed, self.spec.action_chunk)


@dataclass(frozen=True)
class Suite:
    tasks: tuple[str, ...]
    levels: Mapping[str, int]  # task -> its level
    episodes: int
    seeds: tuple[int, ...]
    action_chunks: tuple[int, ...]
    cell: str  # the cell option as given
    cell_path: str
    cameras: tuple[str, ...]
    planner: str = "oracle"
    policy: str = "geometric"
    device: str | None = None
    max_steps: int = 25
    source: str | None = None  # the TOML file, when there was one

    def units(self) -> list[Unit]:
        """Every episode, in a fixed order: AC, suite seed, task, episode."""
        return [Unit(EpisodeSpec(t, scene_seed(s, i), ac), s, i)
                for ac in self.action_chunks for s in self.seeds for t in self.tasks for i in range(self.episodes)]

    def bundles(self) -> dict[str, str]:
        """role -> bundle directory, for the planner and policy that are bundles."""
        return {role: path for role, path, builtin in (("planner", self.planner, "oracle"),
                                                       ("policy", self.policy, "geometric")) if path != builtin}

    def settings(self) -> dict[str, Any]:
        """What decides an outcome besides the unit's task, scene seed and AC: a resumed run must match."""
        from gondola_rt.bundle import sha256_file
        from gondola_rt.util.provenance import bundle_sha256

        def model(value: str, builtin: str) -> str:
            return value if value == builtin else f"bundle sha256 {bundle_sha256(value)}"

        return {"cell_sha256": sha256_file(Path(self.cell_path)), "cameras": list(self.cameras),
                "planner": model(self.planner, "oracle"), "policy": model(self.policy, "geometric"),
                "device": self.device, "max_steps": self.max_steps}

    def to_dict(self) -> dict[str, Any]:
        return {"tasks": list(self.tasks), "levels": dict(self.levels), "episodes": self.episodes,
                "seeds": list(self.seeds), "action_chunks": list(self.action_chunks), "cell": self.cell,
                "cell_path": self.cell_path, "cameras": list(self.cameras), "planner": self.planner,
                "policy": self.policy, "device": self.device, "max_steps": self.max_steps, "source": self.source}


def scene_seed(suite_seed: int, episode: int) -> int:
    return suite_seed * SEED_STRIDE + episode


def read_toml(path: str | Path) -> dict[str, Any]:
    """The suite fields of a TOML file (top-level keys, or a [suite] table); unknown keys are errors."""
    p = Path(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as e:
        raise SuiteError(f"--suite {str(p)!r}: cannot read it ({e.strerror or e})") from None
    except tomllib.TOMLDecodeError as e:
        raise SuiteError(f"--suite {str(p)!r}: not valid TOML ({e})") from None
    table = raw.get("suite", raw) if isinstance(raw.get("suite"), dict) else raw
    if table is not raw and set(raw) - {"suite"}:
        raise SuiteError(f"{p}: keys outside [suite]: {', '.join(sorted(set(raw) - {'suite'}))}; put them in [suite]")
    for key in table:
        if key not in SUITE_KEYS:
            raise SuiteError(f"{p}: unknown key {key!r}{did_you_mean(key, SUITE_KEYS)} (known: {', '.join(SUITE_KEYS)})")
    return dict(table)


@dataclass
class SuiteInput:
    """The suite fields as given (TOML values, overridden by options); None = not given."""

    values: dict[str, Any] = field(default_factory=dict)
    where: dict[str, str] = field(default_factory=dict)  # field -> "--option" or "FILE: key"
    source: str | None = None  # the TOML file

    def set(self, key: str, value: Any, where: str) -> None:
        if value is not None:
            self.values[key] = value
            self.where[key] = where


def _int_list(inp: SuiteInput, key: str, *, lo: int, hi: int | None = None) -> list[int] | None:
    v = inp.values.get(key)
    if v is None:
        return None
    items = v if isinstance(v, list) else [v]
    out: list[int] = []
    for x in items:
        ok = isinstance(x, int) and not isinstance(x, bool) and x >= lo and (hi is None or x <= hi)
        if not ok:
            allowed = f"{lo}..{hi}" if hi is not None else f">= {lo}"
            raise SuiteError(f"{inp.where[key]}: expected integers {allowed} ({SUITE_KEYS[key]}), got {x!r}")
        if x not in out:
            out.append(x)
    return out


def _str(inp: SuiteInput, key: str) -> str | None:
    v = inp.values.get(key)
    if v is not None and not isinstance(v, str):
        raise SuiteError(f"{inp.where[key]}: expected a string ({SUITE_KEYS[key]}), got {v!r}")
    return v


def _model(inp: SuiteInput, key: str, builtin: str) -> str:
    value = _str(inp, key) or builtin
    if value == builtin:
        return value
    return model_option(key, value, inp.where[key], SuiteError)


def build_suite(inp: SuiteInput) -> Suite:
    """Check the fields against the registered tasks and the cell files; the defaults are GemBench's."""
    from gondola_rt.cell.option import CellOptionError, choose_cell
    from gondola_rt.sim.tasks import all_tasks

    registry = all_tasks()
    names: list[str] = []
    for t in inp.values.get("tasks") or []:
        if not isinstance(t, str) or t not in registry:
            hint = did_you_mean(str(t), registry)
            raise SuiteError(f"{inp.where['tasks']}: unknown task {t!r}{hint} (gondola-rt --sim --list-tasks names them)")
        if t not in names:
            names.append(t)
    for lv in _int_list(inp, "levels", lo=1, hi=4) or []:
        members = [n for n, c in registry.items() if c.level == lv]
        if not members:
            raise SuiteError(f"{inp.where['levels']}: no tasks are registered at level {lv}")
        names += [n for n in members if n not in names]
    if not names:
        raise SuiteError("the suite has no tasks: give --level N and/or --task NAME, or a --suite FILE.toml with "
                         "levels = [...] or tasks = [...] (docs/eval.md)")
    episodes = _int_list(inp, "episodes", lo=1, hi=SEED_STRIDE)
    if episodes is not None and len(episodes) != 1:
        raise SuiteError(f"{inp.where['episodes']}: expected one integer, got {inp.values['episodes']!r}")
    seeds = _int_list(inp, "seeds", lo=0) or list(DEFAULT_SEEDS)
    acs = _int_list(inp, "ac", lo=1, hi=5) or [1]
    bad = [a for a in acs if a not in AC_CHOICES]
    if bad:
        raise SuiteError(f"{inp.where['ac']}: the action chunk is 1 or 5, got {bad[0]}")
    max_steps = _int_list(inp, "max_steps", lo=1)
    cams = _int_list(inp, "cams", lo=1)
    try:
        cell = choose_cell(_str(inp, "cell"), cams[0] if cams else None)
    except CellOptionError as e:
        where = " / ".join(inp.where[k] for k in ("cell", "cams") if k in inp.where)
        raise SuiteError(f"{where + ': ' if where else ''}{e}") from None
    planner, policy = _model(inp, "planner", "oracle"), _model(inp, "policy", "geometric")
    device = _str(inp, "device")
    if device is not None:
        if planner == "oracle" and policy == "geometric":
            raise SuiteError(f"{inp.where['device']} {device!r} has no effect: the oracle planner and the geometric "
                             "policy run no ONNX model (give a planner or policy bundle, or drop the device)")
        from gondola_rt.bundle.providers import ProviderError, choose_providers

        try:
            choose_providers(device, source=inp.where["device"])
        except ProviderError as e:
            raise SuiteError(f"{inp.where['device']} {device}: {e}") from None
    return Suite(
        tasks=tuple(names), levels={n: int(registry[n].level) for n in names},
        episodes=episodes[0] if episodes else DEFAULT_EPISODES, seeds=tuple(seeds), action_chunks=tuple(acs),
        cell=cell.option, cell_path=str(cell.cell.path), cameras=tuple(cell.cameras), planner=planner,
        policy=policy, device=device, max_steps=max_steps[0] if max_steps else 25,
        source=inp.source,
    )


OPTION_NAMES = {"levels": "--level", "tasks": "--task", "seeds": "--seeds", "episodes": "--episodes", "ac": "--ac",
                "cell": "--cell", "cams": "--cams", "planner": "--planner", "policy": "--policy", "device": "--device",
                "max_steps": "--max-steps"}


def suite_input(toml: str | None, options: Mapping[str, Any]) -> SuiteInput:
    """The TOML file's fields (when given), then each option that was given (`options`: key ->
    value, None = not given)."""
    inp = SuiteInput(source=toml)
    if toml:
        for k, v in read_toml(toml).items():
            inp.set(k, v, f"{toml}: {k}")
    for k, v in options.items():
        inp.set(k, v, OPTION_NAMES.get(k, f"--{k.replace('_', '-')}"))
    return inp


def parse_int_list(text: str, what: str) -> list[int]:
    """'0,1,2', '0-4' or a mix ('0-2,7') as integers; ValueError naming `what`."""
    out: list[int] = []
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            rng: Sequence[int] = range(int(lo), int(hi) + 1) if sep else [int(part)]
        except ValueError:
            raise OptionError(f"{what} {text!r}: expected integers such as 0,1,2 or a range 0-4") from None
        if sep and int(hi) < int(lo):
            raise OptionError(f"{what} {text!r}: the range {part} is empty (write LOW-HIGH)")
        out += [x for x in rng if x not in out]
    if not out:
        raise OptionError(f"{what} {text!r}: no values")
    return out
