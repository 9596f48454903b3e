"""The model bundle (docs/bundle.md): one folder with manifest.json and the ONNX graphs it lists,
read by the planner and the motion policy alike.

- `schema`: the manifest as typed dataclasses, the format's names (`MANIFEST`, `FORMAT`,
  `PLANNER_GRAPHS`) and `BundleError`;
- `validate`: the manifest parsed field by field against the contract table, each error naming
  the field path;
- `hashing`: each listed file's sha256 against the manifest's;
- `providers`: which onnxruntime execution providers the sessions get (`--device`, GONDOLA_EP);
- `memory`: whether the graphs to load fit in the memory available, before any session;
- `sessions`: session options and one checked session per graph (`load_bundle`).

Importing this package loads neither onnxruntime nor the planner, the policy or the simulator.
"""

from gondola_rt.bundle.hashing import sha256_file, verify_files
from gondola_rt.bundle.schema import (
    FORMAT, MANIFEST, PLANNER_GRAPHS, PRECISIONS, SUPPORTED_VERSIONS, BundleError, ChatTemplate, FileRef, GraphSpec,
    LLMSpec, Manifest, Sam2Spec, TensorSpec, VisionSpec,
)
from gondola_rt.bundle.sessions import NO_ARENA_GRAPHS, Bundle, check_session_io, load_bundle, session_options
from gondola_rt.bundle.validate import check_contract, contract_io, parse_manifest, read_manifest

__all__ = [
    "FORMAT", "MANIFEST", "NO_ARENA_GRAPHS", "PLANNER_GRAPHS", "PRECISIONS", "SUPPORTED_VERSIONS",
    "Bundle", "BundleError", "ChatTemplate", "FileRef", "GraphSpec", "LLMSpec", "Manifest", "Sam2Spec", "TensorSpec",
    "VisionSpec", "check_contract", "check_session_io", "contract_io", "load_bundle", "parse_manifest",
    "read_manifest", "session_options", "sha256_file", "verify_files",
]
