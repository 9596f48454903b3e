"""gondola-rt: the edge runtime for the Gondola grounded VLM planner.

The Rust fusion core is `gondola_rt._core` (wrapped by `gondola_rt.fusion`); nothing here
imports it eagerly, so the pure-Python parts import without the extension built.
"""

__version__ = "0.1.0"
