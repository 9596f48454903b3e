//! The K camera views of one observation, validated, and their back-projection (steps 1–3).

use crate::fusion::error::{FusionError, Result};
use crate::fusion::geometry::{Intrinsics, Rigid, Workspace};
use crate::fusion::labels::{LABEL_LOCATION, LABEL_NO_MASK, LABEL_OBJECT, LABEL_ROBOT};
use crate::fusion::simd;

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
        // Checked: sizes whose product wraps would pass the length checks with short arrays.
        let n = k
            .checked_mul(h)
            .and_then(|kh| kh.checked_mul(w))
            .filter(|n| n.checked_mul(3).is_some() && k.checked_mul(16).is_some())
            .ok_or_else(|| {
                FusionError::input(
                    "depth",
                    format!("(K,H,W)=({k},{h},{w}) is too large to address"),
                )
            })?;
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

    /// The label image row that starts at stream pixel `start` (None without label images).
    #[inline(always)]
    pub fn label_row(&self, start: usize) -> Option<&'a [u8]> {
        self.labels.map(|l| &l[start..start + self.w])
    }

    /// The colour image row (`3 * W` bytes) that starts at stream pixel `start`.
    #[inline(always)]
    pub fn rgb_row(&self, start: usize) -> Option<&'a [u8]> {
        self.rgb.map(|c| &c[3 * start..3 * (start + self.w)])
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

    /// As `for_each_pixel`, but only for points inside `crop` (steps 1–2 fused).
    #[inline(always)]
    pub fn for_each_pixel_in<F: FnMut(usize, [f64; 3])>(
        &self,
        view: usize,
        rows: std::ops::Range<usize>,
        crop: Option<&Workspace>,
        mut emit: F,
    ) {
        self.for_each_row_in(view, rows, crop, |row: RowPoints<'_>| {
            for j in 0..row.len() {
                emit(row.index(j), row.point(j));
            }
        });
    }

    /// The fused pass of steps 1–2, one image row at a time: `emit` gets each row's points inside
    /// `crop` (all valid points without it) as a batch in column order. World z is computed first,
    /// for every pixel, and tested before x and y: table and background pixels, the majority, cost
    /// a third of the transform. Each coordinate is the same expression as in `Rigid::apply`. The
    /// pass runs compiled for the widest instruction set the CPU has (`simd`), same bits on each.
    #[inline(always)]
    pub fn for_each_row_in<F: FnMut(RowPoints<'_>)>(
        &self,
        view: usize,
        rows: std::ops::Range<usize>,
        crop: Option<&Workspace>,
        emit: F,
    ) {
        self.for_each_row_on(simd::isa(), view, rows, crop, emit);
    }

    /// `for_each_row_in` compiled for `isa` (the baseline path where the CPU lacks it): tests
    /// compare the paths with it.
    #[inline(always)]
    pub fn for_each_row_on<F: FnMut(RowPoints<'_>)>(
        &self,
        isa: simd::Isa,
        view: usize,
        rows: std::ops::Range<usize>,
        crop: Option<&Workspace>,
        emit: F,
    ) {
        let scale = self.depth_scale[view];
        match self.depth {
            Depth::U16(d) => self.dispatch(isa, view, rows, d, scale, crop, emit),
            Depth::F32(d) => self.dispatch(isa, view, rows, d, scale, crop, emit),
        }
    }

    /// Runs `scan` compiled for `isa` where the CPU has it (see `simd`).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn dispatch<T: DepthValue, F: FnMut(RowPoints<'_>)>(
        &self,
        isa: simd::Isa,
        view: usize,
        rows: std::ops::Range<usize>,
        depth: &[T],
        scale: f64,
        crop: Option<&Workspace>,
        emit: F,
    ) {
        match isa {
            #[cfg(target_arch = "x86_64")]
            simd::Isa::Avx512 if simd::has(simd::Isa::Avx512) => {
                // SAFETY: the CPU has AVX-512F (checked in the guard).
                unsafe { self.scan_avx512(view, rows, depth, scale, crop, emit) }
            }
            #[cfg(target_arch = "x86_64")]
            simd::Isa::Avx2 if simd::has(simd::Isa::Avx2) => {
                // SAFETY: the CPU has AVX2 (checked in the guard).
                unsafe { self.scan_avx2(view, rows, depth, scale, crop, emit) }
            }
            _ => self.scan(view, rows, depth, scale, crop, emit),
        }
    }

    /// `scan` compiled for AVX2.
    ///
    /// # Safety
    /// The CPU must support AVX2.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn scan_avx2<T: DepthValue, F: FnMut(RowPoints<'_>)>(
        &self,
        view: usize,
        rows: std::ops::Range<usize>,
        depth: &[T],
        scale: f64,
        crop: Option<&Workspace>,
        emit: F,
    ) {
        self.scan(view, rows, depth, scale, crop, emit);
    }

    /// `scan` compiled for AVX-512F.
    ///
    /// # Safety
    /// The CPU must support AVX-512F.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,avx512f")]
    unsafe fn scan_avx512<T: DepthValue, F: FnMut(RowPoints<'_>)>(
        &self,
        view: usize,
        rows: std::ops::Range<usize>,
        depth: &[T],
        scale: f64,
        crop: Option<&Workspace>,
        emit: F,
    ) {
        self.scan(view, rows, depth, scale, crop, emit);
    }

    /// The per-row loops, monomorphised per depth type. Per row: a branch-free loop (which the
    /// compiler vectorises) computes world z of every pixel and flags those with a valid depth
    /// inside the z range; a compaction loop lists the flagged columns, skipping eight unflagged
    /// pixels per test; a third loop computes x and y of the listed ones and keeps those inside
    /// the box, again without branches.
    #[inline(always)]
    #[allow(clippy::needless_bitwise_bool)] // `&` keeps the loops branch-free
    fn scan<T: DepthValue, F: FnMut(RowPoints<'_>)>(
        &self,
        view: usize,
        rows: std::ops::Range<usize>,
        depth: &[T],
        scale: f64,
        crop: Option<&Workspace>,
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
        let w = self.w;
        let ax: Vec<f64> = (0..w).map(|u| (u as f64 - intr.cx) / intr.fx).collect();
        let mut zs = vec![0.0f64; w];
        let mut wzs = vec![0.0f64; w];
        let mut keep = vec![0u8; w];
        let mut cols = vec![0u32; w];
        let mut out = RowBuf::new(w);
        let base = view * self.h * w;
        for v in rows {
            let ay = (v as f64 - intr.cy) / intr.fy;
            let row = base + v * w;
            let depth_row = &depth[row..row + w];
            // Iterators, not indices: no bounds checks, so this loop vectorises.
            for ((((z_out, wz_out), k_out), d), axu) in zs
                .iter_mut()
                .zip(wzs.iter_mut())
                .zip(keep.iter_mut())
                .zip(depth_row)
                .zip(&ax)
            {
                // `metres` returns 0 for no reading, so such pixels fail `z > 0`.
                let z = d.metres(scale);
                let wz = m[2][0] * (z * axu) + m[2][1] * (z * ay) + m[2][2] * z + m[2][3];
                *z_out = z;
                *wz_out = wz;
                *k_out = u8::from((z > 0.0) & (wz > z_lo) & (wz < z_hi));
            }
            let mut n = 0usize;
            let mut blocks = keep.chunks_exact(8);
            let mut u0 = 0u32;
            for block in blocks.by_ref() {
                let mut word = [0u8; 8];
                word.copy_from_slice(block);
                if u64::from_ne_bytes(word) != 0 {
                    for (j, k) in block.iter().enumerate() {
                        cols[n] = u0 + j as u32;
                        n += usize::from(*k);
                    }
                }
                u0 += 8;
            }
            for (j, k) in blocks.remainder().iter().enumerate() {
                cols[n] = u0 + j as u32;
                n += usize::from(*k);
            }
            let mut kept = 0usize;
            for &c in &cols[..n] {
                let u = c as usize;
                let z = zs[u];
                let (x, y) = (z * ax[u], z * ay);
                let wx = m[0][0] * x + m[0][1] * y + m[0][2] * z + m[0][3];
                let wy = m[1][0] * x + m[1][1] * y + m[1][2] * z + m[1][3];
                out.col[kept] = c;
                out.x[kept] = wx;
                out.y[kept] = wy;
                out.z[kept] = wzs[u];
                let inside =
                    (wx >= ws.min[0]) & (wx < ws.max[0]) & (wy >= ws.min[1]) & (wy < ws.max[1]);
                kept += usize::from(inside);
            }
            if kept > 0 {
                emit(out.row(row, kept));
            }
        }
    }
}

/// A depth image's pixel type and its reading in metres (0 for no reading).
pub trait DepthValue: Copy {
    fn metres(self, scale: f64) -> f64;
}

impl DepthValue for u16 {
    #[inline(always)]
    fn metres(self, scale: f64) -> f64 {
        f64::from(self) * scale
    }
}

impl DepthValue for f32 {
    /// Already metres (`scale` does not apply); NaN, inf, zero and negative readings become 0.
    #[inline(always)]
    fn metres(self, _scale: f64) -> f64 {
        if self > 0.0 && self < f32::INFINITY {
            f64::from(self)
        } else {
            0.0
        }
    }
}

/// Scratch of one row's points (structure of arrays), reused across rows.
struct RowBuf {
    col: Vec<u32>,
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
}

impl RowBuf {
    fn new(w: usize) -> RowBuf {
        RowBuf {
            col: vec![0; w],
            x: vec![0.0; w],
            y: vec![0.0; w],
            z: vec![0.0; w],
        }
    }

    fn row(&self, start: usize, n: usize) -> RowPoints<'_> {
        RowPoints {
            start,
            col: &self.col[..n],
            x: &self.x[..n],
            y: &self.y[..n],
            z: &self.z[..n],
        }
    }
}

/// The points one image row contributed, in column order: world coordinates and columns.
#[derive(Debug, Clone, Copy)]
pub struct RowPoints<'a> {
    /// Stream index of the row's first pixel.
    pub start: usize,
    pub col: &'a [u32],
    pub x: &'a [f64],
    pub y: &'a [f64],
    pub z: &'a [f64],
}

impl RowPoints<'_> {
    #[inline(always)]
    pub fn len(&self) -> usize {
        self.col.len()
    }

    #[inline(always)]
    pub fn is_empty(&self) -> bool {
        self.col.is_empty()
    }

    /// Stream index of point `j`.
    #[inline(always)]
    pub fn index(&self, j: usize) -> usize {
        self.start + self.col[j] as usize
    }

    #[inline(always)]
    pub fn point(&self, j: usize) -> [f64; 3] {
        [self.x[j], self.y[j], self.z[j]]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ID: [f64; 16] = [
        1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
    ];

    /// One 2x2 view at the world origin, without colour.
    fn view_2x2<'a>(
        depth: Depth<'a>,
        depth_scale: Option<&'a [f64]>,
        intrinsics: &'a [f64],
        labels: Option<&'a [u8]>,
    ) -> Result<Views<'a>> {
        Views::new(1, 2, 2, depth, depth_scale, intrinsics, &ID, labels, None)
    }

    /// The (stream index, world point) of every valid pixel of a 2x2 view.
    fn pixels_2x2(depth: Depth<'_>, intrinsics: &[f64]) -> Vec<(usize, [f64; 3])> {
        let views = view_2x2(depth, None, intrinsics, None).expect("views");
        let mut got = vec![];
        views.for_each_pixel(0, 0..2, |i, p| got.push((i, p)));
        got
    }

    #[test]
    fn principal_point_backprojects_on_axis() {
        let depth = [0u16, 1000, 0, 0];
        let got = pixels_2x2(Depth::U16(&depth), &[100.0, 100.0, 1.0, 0.0]);
        assert_eq!(got, vec![(1, [0.0, 0.0, 1.0])]);
    }

    #[test]
    fn float_depth_skips_nan_zero_negative() {
        let depth = [f32::NAN, 0.0, -1.0, 0.5];
        let got = pixels_2x2(Depth::F32(&depth), &[1.0, 1.0, 0.0, 0.0]);
        assert_eq!(got, vec![(3, [0.5, 0.5, 0.5])]);
    }

    /// Every compiled path must give the portable path's points, bit for bit: random depth
    /// (with holes, NaN and negative readings for float depth), a tilted camera, a crop that
    /// cuts through the image, and row widths that are not multiples of the vector width.
    #[test]
    fn simd_paths_equal_the_portable_path() {
        let (k, h, w) = (2, 23, 37);
        let mut state = 7u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            state >> 33
        };
        let d16: Vec<u16> = (0..k * h * w)
            .map(|_| match next() % 10 {
                0 => 0,
                _ => 500 + (next() % 1000) as u16,
            })
            .collect();
        let d32: Vec<f32> = d16
            .iter()
            .enumerate()
            .map(|(i, d)| match i % 17 {
                3 => f32::NAN,
                5 => -1.0,
                _ => f32::from(*d) * 0.001,
            })
            .collect();
        let (s, c) = 0.4f64.sin_cos();
        let pose = [
            1., 0., 0., 0.1, 0., c, -s, -0.2, 0., s, c, 0.3, 0., 0., 0., 1.,
        ];
        let poses: Vec<f64> = pose.iter().chain(&ID).copied().collect();
        let intr = [30.0, 31.0, 18.2, 11.7, 25.0, 25.0, 18.0, 11.0];
        let crop = Workspace::new([-0.2, -0.3, 0.4], [0.25, 0.2, 1.2], 0.6).expect("box");
        let collect = |views: &Views<'_>, isa: simd::Isa, crop: Option<&Workspace>| {
            let mut got: Vec<(usize, [u64; 3])> = vec![];
            for view in 0..k {
                views.for_each_row_on(isa, view, 0..h, crop, |row| {
                    for j in 0..row.len() {
                        let p = row.point(j);
                        got.push((
                            row.index(j),
                            [p[0].to_bits(), p[1].to_bits(), p[2].to_bits()],
                        ));
                    }
                });
            }
            got
        };
        for depth in [Depth::U16(&d16), Depth::F32(&d32)] {
            let views = Views::new(k, h, w, depth, None, &intr, &poses, None, None).expect("views");
            for crop in [None, Some(&crop)] {
                let want = collect(&views, simd::Isa::Portable, crop);
                assert!(
                    want.len() > 20,
                    "the case must keep points, got {}",
                    want.len()
                );
                for isa in [simd::Isa::Avx2, simd::Isa::Avx512] {
                    assert_eq!(collect(&views, isa, crop), want, "{} path", isa.name());
                }
            }
        }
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
        let err = view_2x2(
            Depth::U16(&depth),
            None,
            &[1.0, 1.0, 0.0, 0.0],
            Some(&labels),
        )
        .expect_err("label 1 is not allowed");
        assert!(
            matches!(err, FusionError::Input { ref arg, ref msg } if arg == "labels" && msg.contains("row 1, col 1"))
        );
        assert!(Views::new(0, 2, 2, Depth::U16(&[]), None, &[], &[], None, None).is_err());
        assert!(view_2x2(Depth::U16(&depth), None, &[1.0, 1.0, 0.0], None).is_err());
        assert!(view_2x2(
            Depth::U16(&depth),
            Some(&[0.0]),
            &[1.0, 1.0, 0.0, 0.0],
            None
        )
        .is_err());
    }
}
