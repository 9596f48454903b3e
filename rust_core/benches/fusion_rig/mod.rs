//! The cameras and fusion parameters of the fusion bench scene: `benches/fusion.rs` and
//! `examples/fuse_profile.rs` (which includes this file by path) fuse the same rig.
#![allow(clippy::expect_used)] // tools, not library code: a failed setup may panic

use gondola_core::fusion::dbscan::DbscanParams;
use gondola_core::fusion::geometry::Workspace;
use gondola_core::fusion::pipeline::FusionParams;

/// `k` views of `w`x`h`: a D435's 612 px focal length at 640 wide, scaled to `w`, centred.
pub fn intrinsics(k: usize, h: usize, w: usize) -> Vec<f64> {
    let f = 612.0 * w as f64 / 640.0;
    (0..k)
        .flat_map(|_| [f, f, w as f64 / 2.0, h as f64 / 2.0])
        .collect()
}

/// `k` cameras 1 m up looking down, spread along x.
pub fn poses(k: usize) -> Vec<f64> {
    (0..k)
        .flat_map(|c| {
            [
                1.,
                0.,
                0.,
                -0.2 + 0.1 * c as f64,
                0.,
                -1.,
                0.,
                0.,
                0.,
                0.,
                -1.,
                1.0,
                0.,
                0.,
                0.,
                1.,
            ]
        })
        .collect()
}

/// The cell's fusion defaults over a box around the cameras' footprint.
pub fn params() -> FusionParams {
    FusionParams::new(
        Workspace::new([-0.6, -0.55, -0.05], [0.6, 0.55, 0.75], 0.0).expect("ws"),
        0.01,
        DbscanParams::new(0.02, 5, 0.3).expect("db"),
        4096,
    )
    .expect("params")
}
