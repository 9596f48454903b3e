"""The model bundles that ship with the repository under `models/`, by the short names the CLI takes.

A shipped bundle is an ordinary model bundle (docs/bundle.md); what the registry adds is what a
bundle directory cannot say about itself: the cell whose cameras it was trained on, which becomes
the default `--cell` when it runs. `GONDOLA_MODELS` points at another `models/` folder (for an
installation without the repository's).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from gondola_rt.errors import OptionError

MODELS_ENV = "GONDOLA_MODELS"


class ShippedModelError(OptionError):
    """A shipped model's folder is missing; the message says where it was looked for and what to pass."""


@dataclass(frozen=True)
class ShippedModel:
    name: str        # what --planner takes
    role: str        # "planner" or "policy"
    folder: str      # under models/
    cell: str        # the cell whose cameras rendered its training data: the default --cell
    summary: str     # one line for --help and the run's header


SHIPPED: dict[str, ShippedModel] = {
    "nano": ShippedModel(
        name="nano", role="planner", folder="gondola-nano", cell="gembench4",
        summary="gondola-nano, the planner trained on the stand-in (models/gondola-nano/PROVENANCE.md)"),
    "lotus": ShippedModel(
        name="lotus", role="policy", folder="lotus-nano", cell="gembench4",
        summary="lotus-nano, the 3D-LOTUS++ policy trained on the stand-in (models/lotus-nano/PROVENANCE.md)"),
}

DEFAULT_PLANNER = "nano"


def models_dir() -> Path:
    """`$GONDOLA_MODELS`, else the repository's `models/` beside the `gondola_rt` package."""
    env = os.environ.get(MODELS_ENV)
    return Path(env) if env else Path(__file__).resolve().parents[1] / "models"


def shipped(name: str, role: str) -> ShippedModel | None:
    """The shipped model `name` for `role`, or None when `name` is not a shipped model's name."""
    m = SHIPPED.get(name)
    return m if m is not None and m.role == role else None


def shipped_path(model: ShippedModel) -> Path:
    """The bundle directory of a shipped model; ShippedModelError when it is not there."""
    path = models_dir() / model.folder
    if not (path / "manifest.json").is_file():
        builtin = {"planner": "oracle", "policy": "geometric"}[model.role]
        where = f"${MODELS_ENV}" if os.environ.get(MODELS_ENV) else "the repository's models/ folder"
        raise ShippedModelError(
            f"the shipped {model.role} {model.name!r} is not in {where} ({path} has no manifest.json): run from a "
            f"checkout of the repository, set {MODELS_ENV} to a folder holding {model.folder}/, or pass "
            f"--{model.role} {builtin} or --{model.role} BUNDLE")
    return path


def shipped_by_path(path: str) -> ShippedModel | None:
    """The shipped model whose bundle directory `path` is, if any."""
    try:
        p = Path(path).resolve()
    except OSError:
        return None
    for m in SHIPPED.values():
        if p == (models_dir() / m.folder).resolve():
            return m
    return None
