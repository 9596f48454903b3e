"""The exceptions gondola-rt raises, rooted in one `GondolaError`.

`except GondolaError` catches every failure of the runtime's own making; each subclass names the
part that failed, and the rooms' own classes (`CellOptionError`, `URError`, `SuiteError`, ...)
derive from these. A class whose part rejects bad input (an array of the wrong shape, a bundle
with a missing file, a bad option) also subclasses ValueError, and one whose part fails at run
time (a driver losing its peer) RuntimeError, so code written against the builtin classes keeps
working. `DataError` and `EvalError` have failures of both kinds, so they add no builtin class
themselves and each of their subclasses adds one. The Rust extension raises these classes too:
`gondola_rt._core.FusionError` is `FusionError` here.

This module imports nothing from the package, so the extension can import it at load time.
"""

from __future__ import annotations

__all__ = [
    "GondolaError",
    "FusionError",
    "BundleError",
    "PlannerError",
    "PolicyError",
    "SafetyError",
    "DriverError",
    "KernelError",
    "CellError",
    "SimError",
    "SceneError",
    "RecordError",
    "OptionError",
    "DataError",
    "DatasetError",
    "EvalError",
]


class GondolaError(Exception):
    """Root of every gondola-rt exception."""


class FusionError(GondolaError, ValueError):
    """The fusion core rejected its input (the message names the array or argument and what it
    expected) or failed inside; raised by `gondola_rt._core` and `gondola_rt.fusion`."""


class BundleError(GondolaError, ValueError):
    """A model bundle is missing a file, or a file does not match the bundle's manifest."""


class PlannerError(GondolaError, ValueError):
    """The planner got input it cannot use or produced a plan that does not parse."""


class PolicyError(GondolaError, ValueError):
    """The motion policy rejected its input: a point cloud its PTv3 index computation cannot
    take (raised by `gondola_rt._core.ptv3_indices`), or a bad policy bundle."""


class SafetyError(GondolaError, ValueError):
    """A safety envelope or limit is malformed (a refused motion is a verdict, not an error)."""


class DriverError(GondolaError, RuntimeError):
    """A hardware driver (arm, gripper, camera) failed to connect, answer or recover."""


class KernelError(GondolaError, ValueError):
    """The int4 decode kernels cannot run as asked (a bad kernel option, an unsupported graph)."""


class CellError(GondolaError, ValueError):
    """A cell file that is missing, unreadable or fails validation (the message names the field),
    or a part of the cell that cannot be used as asked: its URDF, kinematics or calibration."""


class SimError(GondolaError, RuntimeError):
    """The pybullet stand-in failed while running (no free spot for an object, a blocked twin,
    a read before the first frame)."""


class SceneError(GondolaError, ValueError):
    """A simulated scene, camera rig or task defined wrongly (a part's shape, a camera on no link,
    a task registered twice); the message names the field."""


class RecordError(GondolaError, ValueError):
    """A recording or results log that cannot be written or read back; the message names the path."""


class OptionError(GondolaError, ValueError):
    """A value given to a command-line option, a setting or an environment variable that cannot be
    used; the message names it and what is allowed (the CLI turns it into a usage error)."""


class DataError(GondolaError):
    """A training dataset, demonstration or annotation that cannot be built, read or converted;
    each subclass adds ValueError (bad input) or RuntimeError (a step that failed)."""


class DatasetError(DataError, ValueError):
    """A demonstration, trajectory, annotation or dataset file that does not hold what it should;
    the message names the file or field."""


class EvalError(GondolaError):
    """An evaluation suite that cannot be run as asked; each subclass adds ValueError (a bad suite,
    option or output folder) or RuntimeError (a cluster that cannot run it)."""
