//! The K camera views of one observation, validated, and their back-projection (steps 1–3).

use crate::error::{CoreError, Result};
use crate::geometry::{Intrinsics, Rigid};

/// Depth images, (K,H,W) row-major: uint16 with a per-view scale, or float32 metres.
#[derive(Debug, Clone, Copy)]
pub enum Depth<'a> {
    U16(&'a [u16]),
    F32(&'a [f32]),
}

/// Point labels from the label images (0 obstacle, 2 object, 3 target location).
pub const ALLOWED_IMAGE_LABELS: [u8; 3] = [0, 2, 3];

#[derive(Debug, Clone)]
pub struct Views<'a> {
    pub k: usize,
    pub h: usize,
    pub w: usize,
    pub depth: Depth<'a>,
    pub depth_scale: Vec<f64>,
    pub intrinsics: Vec<Intrinsics>,
    pub world_from_camera: Vec<Rigid>,
    /// (K,H,W) uint8, or None for all-zero labels.
    pub labels: Option<&'a [u8]>,
    /// (K,H,W,3) uint8, or None for black.
    pub rgb: Option<&'a [u8]>,
}

/// One back-projected pixel.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pixel {
    /// Position in the stream: `(view * H + row) * W + col`.
    pub index: u64,
    pub world: [f64; 3],
    pub rgb: [u8; 3],
    pub label: u8,
}

impl<'a> Views<'a> {
    /// Checks every array against (K,H,W). `intrinsics` is K*4 values, `world_from_camera` K*16.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        k: usize,
        h: usize,
        w: usize,
        depth: Depth<'a>,
        depth_scale: Option<&[f64]>,
        intrinsics: &[f64],
        world_from_camera: &[f64],
        labels: Option<&'a [u8]>,
        rgb: Option<&'a [u8]>,
    ) -> Result<Views<'a>> {
        if k == 0 {
            return Err(CoreError::input(
                "depth",
                "needs at least one view (K >= 1), got K = 0",
            ));
        }
        if h == 0 || w == 0 {
            return Err(CoreError::input(
                "depth",
                format!("images must be non-empty, got H={h} W={w}"),
            ));
        }
        let n = k * h * w;
        let depth_len = match depth {
            Depth::U16(d) => d.len(),
            Depth::F32(d) => d.len(),
        };
        if depth_len != n {
            return Err(CoreError::input(
                "depth",
                format!("expected {n} values for (K,H,W)=({k},{h},{w}), got {depth_len}"),
            ));
        }
        if intrinsics.len() != 4 * k {
            return Err(CoreError::input(
                "intrinsics",
                format!(
                    "expected ({k},4) for K={k} views, got {} values",
                    intrinsics.len()
                ),
            ));
        }
        if world_from_camera.len() != 16 * k {
            return Err(CoreError::input(
                "world_from_camera",
                format!(
                    "expected ({k},4,4) for K={k} views, got {} values",
                    world_from_camera.len()
                ),
            ));
        }
        if let Some(l) = labels {
            if l.len() != n {
                return Err(CoreError::input(
                    "labels",
                    format!(
                        "expected uint8 (K,H,W)=({k},{h},{w}) like depth, got {} values",
                        l.len()
                    ),
                ));
            }
        }
        if let Some(c) = rgb {
            if c.len() != 3 * n {
                return Err(CoreError::input(
                    "rgb",
                    format!(
                        "expected uint8 (K,H,W,3)=({k},{h},{w},3) like depth, got {} values",
                        c.len()
                    ),
                ));
            }
        }
        let depth_scale = match (depth, depth_scale) {
            (_, Some(s)) if s.len() != k => {
                return Err(CoreError::input(
                    "depth_scale",
                    format!("expected ({k},) one scale per view, got {} values", s.len()),
                ))
            }
            (_, Some(s)) => {
                if let Some(bad) = s.iter().find(|x| !(x.is_finite() && **x > 0.0)) {
                    return Err(CoreError::input(
                        "depth_scale",
                        format!("scales must be finite and > 0, got {bad}"),
                    ));
                }
                s.to_vec()
            }
            (Depth::U16(_), None) => vec![0.001; k],
            (Depth::F32(_), None) => vec![1.0; k],
        };
        let intr = (0..k)
            .map(|i| {
                Intrinsics::from_slice(&intrinsics[4 * i..4 * i + 4], &format!("intrinsics[{i}]"))
            })
            .collect::<Result<Vec<_>>>()?;
        let poses = (0..k)
            .map(|i| {
                Rigid::from_4x4(
                    &world_from_camera[16 * i..16 * i + 16],
                    &format!("world_from_camera[{i}]"),
                )
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(Views {
            k,
            h,
            w,
            depth,
            depth_scale,
            intrinsics: intr,
            world_from_camera: poses,
            labels,
            rgb,
        })
    }

    pub fn num_pixels(&self) -> usize {
        self.k * self.h * self.w
    }

    /// Back-projects rows `rows` of view `view`, calling `emit` for each valid pixel in row-major order.
    /// Fails on the first label value outside {0, 2, 3}.
    #[inline]
    pub fn for_each_pixel<F: FnMut(Pixel)>(
        &self,
        view: usize,
        rows: std::ops::Range<usize>,
        emit: F,
    ) -> Result<()> {
        let scale = self.depth_scale[view];
        match self.depth {
            Depth::U16(d) => self.scan(
                view,
                rows,
                d,
                |raw: u16| {
                    if raw == 0 {
                        None
                    } else {
                        Some(raw as f64 * scale)
                    }
                },
                emit,
            ),
            Depth::F32(d) => self.scan(
                view,
                rows,
                d,
                |m: f32| {
                    if m.is_finite() && m > 0.0 {
                        Some(m as f64)
                    } else {
                        None
                    }
                },
                emit,
            ),
        }
    }

    /// The per-pixel loop, monomorphised per depth type so the inner loop has no dtype branch.
    #[inline(always)]
    fn scan<T: Copy, M: Fn(T) -> Option<f64>, F: FnMut(Pixel)>(
        &self,
        view: usize,
        rows: std::ops::Range<usize>,
        depth: &[T],
        metres: M,
        mut emit: F,
    ) -> Result<()> {
        let intr = self.intrinsics[view];
        let pose = self.world_from_camera[view];
        let ax: Vec<f64> = (0..self.w)
            .map(|u| (u as f64 - intr.cx) / intr.fx)
            .collect();
        let base = view * self.h * self.w;
        for v in rows {
            let ay = (v as f64 - intr.cy) / intr.fy;
            let row = base + v * self.w;
            let depth_row = &depth[row..row + self.w];
            for (u, (axu, d)) in ax.iter().zip(depth_row).enumerate() {
                let Some(z) = metres(*d) else { continue };
                let i = row + u;
                let label = match self.labels {
                    Some(l) => {
                        let x = l[i];
                        if x != 0 && x != 2 && x != 3 {
                            return Err(CoreError::input(
                                "labels",
                                format!("view {view} pixel (row {v}, col {u}) has label {x}; label images may hold only 0, 2 or 3"),
                            ));
                        }
                        x
                    }
                    None => 0,
                };
                let rgb = match self.rgb {
                    Some(c) => [c[3 * i], c[3 * i + 1], c[3 * i + 2]],
                    None => [0, 0, 0],
                };
                let world = pose.apply([z * axu, z * ay, z]);
                emit(Pixel {
                    index: i as u64,
                    world,
                    rgb,
                    label,
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ID: [f64; 16] = [
        1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
    ];

    #[test]
    fn principal_point_backprojects_on_axis() {
        let depth = [0u16, 1000, 0, 0];
        let views = Views::new(
            1,
            2,
            2,
            Depth::U16(&depth),
            None,
            &[100.0, 100.0, 1.0, 0.0],
            &ID,
            None,
            None,
        )
        .expect("views");
        let mut got = vec![];
        views.for_each_pixel(0, 0..2, |p| got.push(p)).expect("ok");
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].world, [0.0, 0.0, 1.0]);
    }

    #[test]
    fn float_depth_skips_nan_zero_negative() {
        let depth = [f32::NAN, 0.0, -1.0, 0.5];
        let views = Views::new(
            1,
            2,
            2,
            Depth::F32(&depth),
            None,
            &[1.0, 1.0, 0.0, 0.0],
            &ID,
            None,
            None,
        )
        .expect("views");
        let mut got = vec![];
        views.for_each_pixel(0, 0..2, |p| got.push(p)).expect("ok");
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].world, [0.5, 0.5, 0.5]);
    }

    #[test]
    fn bad_label_and_shapes_are_errors() {
        let depth = [1u16; 4];
        let labels = [0u8, 2, 3, 1];
        let views = Views::new(
            1,
            2,
            2,
            Depth::U16(&depth),
            None,
            &[1.0, 1.0, 0.0, 0.0],
            &ID,
            Some(&labels),
            None,
        )
        .expect("views");
        let err = views
            .for_each_pixel(0, 0..2, |_| ())
            .expect_err("label 1 is not allowed");
        assert!(matches!(err, CoreError::Input { ref arg, .. } if arg == "labels"));
        assert!(Views::new(0, 2, 2, Depth::U16(&[]), None, &[], &[], None, None).is_err());
        assert!(Views::new(
            1,
            2,
            2,
            Depth::U16(&depth),
            None,
            &[1.0, 1.0, 0.0],
            &ID,
            None,
            None
        )
        .is_err());
        assert!(Views::new(
            1,
            2,
            2,
            Depth::U16(&depth),
            Some(&[0.0]),
            &[1.0, 1.0, 0.0, 0.0],
            &ID,
            None,
            None
        )
        .is_err());
    }
}
