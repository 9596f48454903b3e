//! PointTransformerV3 index computation for the ONNX motion policy (docs/policy.md §2).
//!
//! Everything irregular in PTv3 happens here, so the `policy` graph is only gathers, matmuls,
//! attention and reductions. One job per part:
//! - `grid`: the stage-0 voxel grid of the centred cloud;
//! - `serialize`: the serialisation codes (z, z-trans, hilbert, hilbert-trans) and the per-stage
//!   serialized order;
//! - `conv`: submanifold sparse-conv neighbour tables (spconv's repeated-voxel semantics) as rule
//!   books, and the stage-0 voxels;
//! - `attention`: the attention patches and their inverse;
//! - `index`: the bundle of one forward, stage by stage, with grid pooling (clusters and the
//!   unpooling inverse) between stages.
//!
//! The numpy reference `tests/ptv3_index_reference.py` implements the same definitions; the
//! Python tests compare the two bit for bit.

mod attention;
mod conv;
mod error;
mod grid;
mod index;
mod serialize;
#[cfg(test)]
mod tests;

pub use conv::RuleBook;
pub use error::{Ptv3Error, Result};
pub use grid::grid_coords;
pub use index::{ptv3_indices, Ptv3Index, Ptv3Params, Stage};
pub use serialize::{hilbert_code, z_order_code, Order};

/// Largest serialisation depth (bits per coordinate): PTv3 packs 3 x 16 bits in an int64 code.
pub const MAX_DEPTH: u32 = 16;
/// Number of serialisation orders.
pub const NUM_ORDERS: usize = 4;

/// Element type of every index table: the graph takes int32 (half the bytes of int64 to write and
/// gather; `TooMany` keeps every row number below i32::MAX).
pub type Idx = i32;
