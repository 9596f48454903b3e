//! The K camera views of one observation, validated, and their back-projection (steps 1–3).

use crate::fusion::error::{FusionError, Result};
use crate::fusion::geometry::{Intrinsics, Rigid, Workspace};
use crate::fusion::labels::{LABEL_LOCATION, LABEL_NO_MASK, LABEL_OBJECT, LABEL_ROBOT};

/// Depth images, (K,H,W) row-major: uint16 with a per-view scale, or float32 metres.
#[derive(Debug, Clone, Copy)]
pub enum Depth<'a> {
    U16(&'a [u16]),
    F32(&'a [f32]),
}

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

/// Label images may hold only these values; one vectorisable pass finds any other.
fn check_labels(labels: &[u8], h: usize, w: usize) -> Result<()> {
    // labels::IMAGE_LABELS: everything up to LABEL_LOCATION but the robot's label
    let bad = |x: &u8| *x == LABEL_ROBOT || *x > LABEL_LOCATION;
    // An OR-fold per chunk vectorises; `any` with its early exit does not.
    let clean = labels
        .chunks(4096)
        .all(|c| !c.iter().fold(false, |acc, x| acc | bad(x)));
    if clean {
        return Ok(());
    }
    let i = labels.iter().position(bad).unwrap_or(0);
    let (view, rest) = (i / (h * w), i % (h * w));
    Err(FusionError::input(
        "labels",
        format!(
            "view {view} pixel (row {}, col {}) has label {}; label images may hold only \
             {LABEL_NO_MASK} (no mask), {LABEL_OBJECT} (object) or {LABEL_LOCATION} (location)",
            rest / w,
            rest % w,
            labels[i],
        ),
    ))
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
            return Err(FusionError::input(
                "depth",
                "needs at least one view (K >= 1), got K = 0",
            ));
        }
        if h == 0 || w == 0 {
            return Err(FusionError::input(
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
            return Err(FusionError::input(
                "depth",
                format!("expected {n} values for (K,H,W)=({k},{h},{w}), got {depth_len}"),
            ));
        }
        if intrinsics.len() != 4 * k {
            return Err(FusionError::input(
                "intrinsics",
                format!(
                    "expected ({k},4) for K={k} views, got {} values",
                    intrinsics.len()
                ),
            ));
        }
        if world_from_camera.len() != 16 * k {
            return Err(FusionError::input(
                "world_from_camera",
                format!(
                    "expected ({k},4,4) for K={k} views, got {} values",
                    world_from_camera.len()
                ),
            ));
        }
        if let Some(l) = labels {
            if l.len() != n {
                return Err(FusionError::input(
                    "labels",
                    format!(
                        "expected uint8 (K,H,W)=({k},{h},{w}) like depth, got {} values",
                        l.len()
                    ),
                ));
            }
            check_labels(l, h, w)?;
        }
        if let Some(c) = rgb {
            if c.len() != 3 * n {
                return Err(FusionError::input(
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
                return Err(FusionError::input(
                    "depth_scale",
                    format!("expected ({k},) one scale per view, got {} values", s.len()),
                ))
            }
            (_, Some(s)) => {
                if let Some(bad) = s.iter().find(|x| !(x.is_finite() && **x > 0.0)) {
                    return Err(FusionError::input(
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

    /// Label of stream pixel `i` (LABEL_NO_MASK without label images).
    #[inline(always)]
    pub fn label(&self, i: usize) -> u8 {
        self.labels.map_or(LABEL_NO_MASK, |l| l[i])
    }

    /// Colour of stream pixel `i` (black without colour images).
    #[inline(always)]
    pub fn rgb(&self, i: usize) -> [u8; 3] {
        self.rgb
            .map_or([0; 3], |c| [c[3 * i], c[3 * i + 1], c[3 * i + 2]])
    }

    /// Back-projects rows `rows` of view `view`, calling `emit(stream_index, world_point)` for each
    /// valid pixel in row-major order; `stream_index = (view * H + row) * W + col`.
    #[inline(always)]
    pub fn for_each_pixel<F: FnMut(usize, [f64; 3])>(
        &self,
        view: usize,
        rows: std::ops::Range<usize>,
        emit: F,
    ) {
        self.for_each_pixel_in(view, rows, None, emit);
    }

    /// As `for_each_pixel`, but only for points inside `crop` (steps 1–2 fused). World z is
    /// computed first and tested before x and y: table and background pixels, the majority,
    /// cost a third of the transform. Each coordinate is the same expression as in `Rigid::apply`.
    #[inline(always)]
    pub fn for_each_pixel_in<F: FnMut(usize, [f64; 3])>(
        &self,
        view: usize,
        rows: std::ops::Range<usize>,
        crop: Option<&Workspace>,
        emit: F,
    ) {
        let scale = self.depth_scale[view];
        match self.depth {
            Depth::U16(d) => self.scan(view, rows, d, crop, |raw: u16| raw as f64 * scale, emit),
            // NaN, inf, zero and negative readings all become 0 (no reading).
            Depth::F32(d) => self.scan(
                view,
                rows,
                d,
                crop,
                |m: f32| {
                    if m > 0.0 && m < f32::INFINITY {
                        m as f64
                    } else {
                        0.0
                    }
                },
                emit,
            ),
        }
    }

    /// The per-pixel loop, monomorphised per depth type. Two passes per row: a branch-free pass
    /// (which the compiler vectorises) computes world z of every pixel and flags those with a valid
    /// depth inside the z range; a second pass computes x and y for the flagged ones only. Table and
    /// background pixels, the majority, cost a few instructions each.
    #[inline(always)]
    fn scan<T: Copy, M: Fn(T) -> f64, F: FnMut(usize, [f64; 3])>(
        &self,
        view: usize,
        rows: std::ops::Range<usize>,
        depth: &[T],
        crop: Option<&Workspace>,
        metres: M,
        mut emit: F,
    ) {
        let intr = self.intrinsics[view];
        let m = self.world_from_camera[view].m;
        let everywhere = Workspace {
            min: [f64::NEG_INFINITY; 3],
            max: [f64::INFINITY; 3],
            table_height: f64::NEG_INFINITY,
        };
        let ws = crop.unwrap_or(&everywhere);
        // The crop in z is `z > table` and `min_z <= z < max_z`: one strict lower bound
        // (`z >= min_z` is `z > next_down(min_z)` for finite z).
        let z_lo = if ws.table_height >= ws.min[2] {
            ws.table_height
        } else {
            ws.min[2].next_down()
        };
        let z_hi = ws.max[2];
        let ax: Vec<f64> = (0..self.w)
            .map(|u| (u as f64 - intr.cx) / intr.fx)
            .collect();
        let mut zs = vec![0.0f64; self.w];
        let mut keep = vec![false; self.w];
        let base = view * self.h * self.w;
        for v in rows {
            let ay = (v as f64 - intr.cy) / intr.fy;
            let row = base + v * self.w;
            let depth_row = &depth[row..row + self.w];
            // Iterators, not indices: no bounds checks, so this loop vectorises.
            for (((z_out, k_out), d), axu) in
                zs.iter_mut().zip(keep.iter_mut()).zip(depth_row).zip(&ax)
            {
                // `metres` returns 0 for no reading, so such pixels fail `z > 0`.
                let z = metres(*d);
                let wz = m[2][0] * (z * axu) + m[2][1] * (z * ay) + m[2][2] * z + m[2][3];
                *z_out = z;
                *k_out = (z > 0.0) && (wz > z_lo) && (wz < z_hi);
            }
            for u in 0..self.w {
                if !keep[u] {
                    continue;
                }
                let z = zs[u];
                let (x, y) = (z * ax[u], z * ay);
                let wx = m[0][0] * x + m[0][1] * y + m[0][2] * z + m[0][3];
                if !(wx >= ws.min[0] && wx < ws.max[0]) {
                    continue;
                }
                let wy = m[1][0] * x + m[1][1] * y + m[1][2] * z + m[1][3];
                if !(wy >= ws.min[1] && wy < ws.max[1]) {
                    continue;
                }
                let wz = m[2][0] * x + m[2][1] * y + m[2][2] * z + m[2][3];
                emit(row + u, [wx, wy, wz]);
            }
        }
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
        views.for_each_pixel(0, 0..2, |i, p| got.push((i, p)));
        assert_eq!(got, vec![(1, [0.0, 0.0, 1.0])]);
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
        views.for_each_pixel(0, 0..2, |i, p| got.push((i, p)));
        assert_eq!(got, vec![(3, [0.5, 0.5, 0.5])]);
    }

    #[test]
    fn label_images_accept_exactly_the_image_labels() {
        for v in 0..=u8::MAX {
            let ok = check_labels(&[v], 1, 1).is_ok();
            assert_eq!(
                ok,
                crate::fusion::labels::IMAGE_LABELS.contains(&v),
                "label {v}"
            );
        }
    }

    #[test]
    fn bad_label_and_shapes_are_errors() {
        let depth = [1u16; 4];
        let labels = [0u8, 2, 3, 1];
        let err = Views::new(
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
        .expect_err("label 1 is not allowed");
        assert!(
            matches!(err, FusionError::Input { ref arg, ref msg } if arg == "labels" && msg.contains("row 1, col 1"))
        );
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
