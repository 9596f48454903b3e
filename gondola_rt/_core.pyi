"""Type stubs for the Rust extension `gondola_rt._core` (built from `rust_core/`)."""

from typing import Optional, Sequence, TypeAlias

import numpy as np
from numpy.typing import NDArray

from gondola_rt import errors as _errors

__version__: str

# The fusion functions raise it for bad input (naming the array or argument) and for internal
# failures; ptv3_indices raises gondola_rt.errors.PolicyError. Both are ValueErrors; an argument
# of the wrong Python type is a TypeError.
FusionError: TypeAlias = _errors.FusionError

SHAPE_CAPSULE: int  # 0
SHAPE_BOX: int  # 1

LABELS: dict[str, int]
"""Point labels by name: OBSTACLE 0, ROBOT 1, OBJECT 2, LOCATION 3 (gondola_rt.labels.Label)."""
IMAGE_LABELS: tuple[int, ...]
"""The values a per-view label image may hold: 0 (no mask), 2 (object), 3 (location)."""

class RobotModel:
    """Per-link collision shapes for the robot self-filter, built once (parry3d shapes inside).

    kind (L,) uint8: SHAPE_CAPSULE or SHAPE_BOX; link_from_shape (L,4,4) float64;
    size (L,3) float64: capsule (radius, half_length, 0) along shape z, box half extents;
    gripper (L,) bool: True = points inside get label 1, False = arm link, points removed;
    padding (L,) and scale (L,) float64: inflation `size*scale + padding`.
    """

    def __init__(
        self,
        kind: NDArray[np.uint8],
        link_from_shape: NDArray[np.float64],
        size: NDArray[np.float64],
        gripper: NDArray[np.bool_],
        padding: NDArray[np.float64],
        scale: NDArray[np.float64],
    ) -> None: ...
    @property
    def num_links(self) -> int: ...
    def world_aabbs(self, world_from_link: NDArray[np.float64]) -> NDArray[np.float64]:
        """(L,2,3) min/max corners of the inflated shapes in world (from parry3d)."""
    def classify(
        self, xyz: NDArray[np.float32], world_from_link: NDArray[np.float64]
    ) -> NDArray[np.uint8]:
        """Per point: 0 outside, 1 inside a gripper link, 2 inside an arm link (arm wins)."""
    def contains_exact(
        self, xyz: NDArray[np.float32], world_from_link: NDArray[np.float64]
    ) -> NDArray[np.uint8]:
        """Same as `classify` but through parry3d's exact `contains_point` (slow; for checks)."""

class Fuser:
    """The whole pipeline with its scratch buffers kept between calls."""

    def __init__(
        self,
        workspace_min: tuple[float, float, float],
        workspace_max: tuple[float, float, float],
        table_height: float,
        voxel_size: float = 0.01,
        dbscan_eps: float = 0.02,
        dbscan_min_points: int = 5,
        dbscan_keep_ratio: float = 0.3,
        max_points: int = 4096,
        num_threads: int = 0,
        robot: Optional[RobotModel] = None,
    ) -> None: ...
    @property
    def num_threads(self) -> int:
        """Threads actually used (num_threads=0 resolves to the core count)."""
    def fuse(
        self,
        depth: NDArray[np.uint16] | NDArray[np.float32],
        intrinsics: NDArray[np.float64],
        world_from_camera: NDArray[np.float64],
        labels: Optional[NDArray[np.uint8]] = None,
        rgb: Optional[NDArray[np.uint8]] = None,
        depth_scale: Optional[NDArray[np.float64]] = None,
        world_from_link: Optional[NDArray[np.float64]] = None,
        seed: int = 0,
    ) -> dict:
        """Returns {'xyz': (N,3) f32, 'rgb': (N,3) u8, 'label': (N,) u8, 'features': (N,4) f32,
        'centroid': (3,) f32, 'num_points': int (points that entered the voxel grid: in the box,
        above the table, not on an arm link), 'num_voxels': int (before sampling),
        'timings_ms': {'backproject': .., 'voxel': .., 'dbscan': .., 'sample': .., 'total': ..}}."""

def backproject(
    depth: NDArray[np.uint16] | NDArray[np.float32],
    intrinsics: NDArray[np.float64],
    world_from_camera: NDArray[np.float64],
    labels: Optional[NDArray[np.uint8]] = None,
    rgb: Optional[NDArray[np.uint8]] = None,
    depth_scale: Optional[NDArray[np.float64]] = None,
    num_threads: int = 0,
) -> tuple[NDArray[np.float32], NDArray[np.uint8], NDArray[np.uint8]]:
    """Step 1 + 3: every valid pixel as world xyz (N,3) f32, rgb (N,3) u8, label (N,) u8."""

def crop_mask(
    xyz: NDArray[np.float32],
    workspace_min: tuple[float, float, float],
    workspace_max: tuple[float, float, float],
    table_height: float,
) -> NDArray[np.bool_]:
    """Step 2: True where min <= p < max and z > table_height."""

def voxel_downsample(
    xyz: NDArray[np.float32],
    rgb: NDArray[np.uint8],
    label: NDArray[np.uint8],
    voxel_size: float,
    origin: tuple[float, float, float],
) -> tuple[NDArray[np.float32], NDArray[np.uint8], NDArray[np.uint8]]:
    """Step 5 (hash grid): mean xyz and rgb per voxel, label by priority 2 > 3 > 1 > 0."""

def dbscan_clean(
    xyz: NDArray[np.float32],
    label: NDArray[np.uint8],
    eps: float = 0.02,
    min_points: int = 5,
    keep_ratio: float = 0.3,
) -> NDArray[np.uint8]:
    """Step 6: new labels; label-2/3 points outside kept clusters become 0."""

def sample_indices(n: int, max_points: int, seed: int) -> NDArray[np.uint32]:
    """Step 7: sorted indices of the kept points (all of them when n <= max_points)."""

def policy_features(
    xyz: NDArray[np.float32], table_height: float
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Step 8: features (N,4) = [xyz - centroid, z - table_height], centroid (3,)."""

def ptv3_indices(
    coord: NDArray[np.float32],
    orders: Sequence[int],
    patch_size: Sequence[int],
    grid_size: float = 0.01,
    stem_kernel: int = 5,
    kernel: int = 3,
    dense_conv: bool = False,
    debug: bool = False,
) -> dict[str, NDArray[np.int32]]:
    """The PTv3 index tensors of the motion policy graph (docs/policy.md §2), int32, keyed by the
    graph's input names: stem_nbr (N,stem_kernel³), vox_members (V,M), conv_in{s} / conv_out{s}
    (H_s,) and conv_off{s} (kernel³+1,) (the block conv's rule book), attn{s} (P_s,K_s),
    attn_inv{s} (N_s,), pool{s} (N_s,M_s) and unpool{s} (N_{s-1},) for s >= 1. dense_conv=True
    (or debug) adds the dense conv{s} (N_s,kernel³) tables (the torch definition's input).

    coord (N,3) float32 = the centred xyz; orders: one of 0 z, 1 z-trans, 2 hilbert,
    3 hilbert-trans per stage; patch_size: the attention patch size per stage (its length is the
    number of stages). debug=True adds grid{s} (N_s,3) and codes{s} (4,N_s) (int64), order{s}
    (N_s,) and depth{s} (int). Releases the GIL. gondola_rt.errors.PolicyError (a ValueError) or
    TypeError names the bad argument.
    """

def set_portable_fusion(on: bool) -> None:
    """Run only the portable (baseline x86-64 / scalar) fusion pixel pass (True) or the widest
    this CPU has (False, the default), from the next call on. Every path gives the same bits; the
    switch lets a test compare them on any CPU."""

def fusion_isa() -> str:
    """The instruction set the fusion pixel pass runs on here: "avx512f", "avx2" or "portable"
    (always "portable" while set_portable_fusion(True))."""

def q4_fast_path() -> bool:
    """Whether the int4 decode kernels (this library's onnxruntime custom ops gondola.cpu::MatMulQ4,
    DecodeLayerQ4 and DecodeHeadQ4, see gondola_rt/planner/cpu_kernels/) run their AVX-512 VNNI
    path on this CPU."""

def set_portable_kernels(on: bool) -> None:
    """Run only the portable int4 decode kernels (True) or the fastest this CPU has (False, the
    default), from the next call on: a CPU with AVX-512 VNNI can test the path other CPUs take.
    While set, q4_fast_path() is False."""
