//! Multi-view RGB-D fusion (docs/fusion.md): the K camera views of one observation become the
//! labelled, voxelised point cloud the motion policy reads. One stage per module, in pipeline
//! order: `labels` (the point labels they share), `views` (validation, back-projection), `geometry` (transforms, workspace crop),
//! `robot` (the self-filter), `voxel` (downsampling), `dbscan` (clean-up), `sample` (seeded
//! subsampling and policy features), `simd` (runtime CPU dispatch of the pixel pass); `pipeline` runs them in as few passes as the semantics allow.

pub mod dbscan;
pub mod error;
pub mod geometry;
pub mod labels;
pub mod pipeline;
pub mod robot;
pub mod sample;
pub mod simd;
pub mod views;
pub mod voxel;

pub use error::{FusionError, Result};
