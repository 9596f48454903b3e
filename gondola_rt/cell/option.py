"""`--cell NAME|PATH` and `--cams N`, with one meaning for `--sim` and `--robot`: the cell file (a
built-in name or a path to a cell .json), and how many of its cameras the run uses (the first N,
in the file's order; default all)."""

from __future__ import annotations

from dataclasses import dataclass

from gondola_rt.errors import OptionError
from gondola_rt.cell import BUILTIN_CELLS, Cell, CellError, load_cell
from gondola_rt.util.suggest import did_you_mean

DEFAULT_CELL = "d435x3"


class CellOptionError(OptionError):
    """A --cell or --cams value that cannot be used; the message names the option(s)."""


@dataclass(frozen=True)
class CellChoice:
    cell: Cell
    option: str  # the --cell value as given (or the default name)
    cameras: tuple[str, ...]  # the cameras the run uses


def choose_cell(cell: str | None, cams: int | None) -> CellChoice:
    name = cell or DEFAULT_CELL
    try:
        loaded = load_cell(name)
    except (CellError, OSError) as e:
        hint = did_you_mean(name, BUILTIN_CELLS) if not name.endswith(".json") else ""
        raise CellOptionError(f"--cell {name!r}: {e}{hint}") from None
    names = loaded.camera_names
    if cams is not None and not 1 <= cams <= len(names):
        raise CellOptionError(
            f"--cams {cams} disagrees with --cell {name}: that cell has {len(names)} cameras ({', '.join(names)}); "
            f"give --cams 1..{len(names)}, or a --cell with more cameras")
    return CellChoice(loaded, name, names[:cams] if cams else names)
