"""The exceptions gondola-rt raises, rooted in one `GondolaError`.

`except GondolaError` catches every failure of the runtime's own making; each subclass names the
part that failed. A class whose part rejects bad input (an array of the wrong shape, a bundle
with a missing file, a bad option) also subclasses ValueError, and one whose part fails at run
time (a driver losing its peer) RuntimeError, so code written against the builtin classes keeps
working. The Rust extension raises these classes too: `gondola_rt._core.FusionError` is
`FusionError` here.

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
