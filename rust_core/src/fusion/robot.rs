//! Robot self-filter: one inflated capsule or box per link. parry3d builds the shapes, gives their
//! world AABBs and answers exact queries; the hot path culls by AABB and uses closed-form tests.

use crate::fusion::error::{FusionError, Result};
use crate::fusion::geometry::Rigid;
use nalgebra::{Isometry3, Point3, Vector3};
use parry3d_f64::query::PointQuery;
use parry3d_f64::shape::{Capsule, Cuboid};

pub const SHAPE_CAPSULE: u8 = 0;
pub const SHAPE_BOX: u8 = 1;

/// What a point is with respect to the robot.
pub const OUTSIDE: u8 = 0;
pub const IN_GRIPPER: u8 = 1;
pub const IN_ARM: u8 = 2;

#[derive(Debug, Clone)]
enum Inflated {
    /// Axis = shape z, segment from -half_length to +half_length.
    Capsule {
        radius: f64,
        half_length: f64,
        parry: Capsule,
    },
    Cuboid {
        half: [f64; 3],
        parry: Cuboid,
    },
}

#[derive(Debug, Clone)]
struct LinkShape {
    link_from_shape: Rigid,
    inflated: Inflated,
    gripper: bool,
}

/// The robot's shapes, built once.
#[derive(Debug, Clone)]
pub struct RobotModel {
    links: Vec<LinkShape>,
}

/// The shapes posed for one frame.
#[derive(Debug, Clone)]
pub struct PosedRobot<'a> {
    model: &'a RobotModel,
    shape_from_world: Vec<Rigid>,
    /// world_from_shape for parry's exact queries.
    isometries: Vec<Isometry3<f64>>,
    aabbs: Vec<([f64; 3], [f64; 3])>,
    union: ([f64; 3], [f64; 3]),
}

impl RobotModel {
    /// `link_from_shape` is L row-major 4x4s, `size` L triples (capsule: radius, half_length, _; box: half extents).
    pub fn new(
        kind: &[u8],
        link_from_shape: &[f64],
        size: &[f64],
        gripper: &[bool],
        padding: &[f64],
        scale: &[f64],
    ) -> Result<RobotModel> {
        let l = kind.len();
        let check = |arg: &str, got: usize, want: usize, form: &str| {
            if got == want {
                Ok(())
            } else {
                Err(FusionError::input(
                    arg,
                    format!("expected {form} for {l} links, got {got} values"),
                ))
            }
        };
        check("link_from_shape", link_from_shape.len(), 16 * l, "(L,4,4)")?;
        check("size", size.len(), 3 * l, "(L,3)")?;
        check("gripper", gripper.len(), l, "(L,)")?;
        check("padding", padding.len(), l, "(L,)")?;
        check("scale", scale.len(), l, "(L,)")?;
        let mut links = Vec::with_capacity(l);
        for i in 0..l {
            let pose = Rigid::from_4x4(
                &link_from_shape[16 * i..16 * i + 16],
                &format!("link_from_shape[{i}]"),
            )?;
            let (pad, sc) = (padding[i], scale[i]);
            if !pad.is_finite() || pad < 0.0 {
                return Err(FusionError::input(
                    format!("padding[{i}]"),
                    format!("must be finite and >= 0, got {pad}"),
                ));
            }
            if !sc.is_finite() || sc <= 0.0 {
                return Err(FusionError::input(
                    format!("scale[{i}]"),
                    format!("must be finite and > 0, got {sc}"),
                ));
            }
            let s = &size[3 * i..3 * i + 3];
            let inflated = match kind[i] {
                SHAPE_CAPSULE => {
                    let (r, h) = (s[0], s[1]);
                    if !(r.is_finite() && r > 0.0 && h.is_finite() && h >= 0.0) {
                        return Err(FusionError::input(
                            format!("size[{i}]"),
                            format!("capsule needs radius > 0 and half_length >= 0, got {s:?}"),
                        ));
                    }
                    let radius = r * sc + pad;
                    let half_length = h * sc;
                    if !(radius.is_finite() && half_length.is_finite()) {
                        return Err(inflated_too_large(i, s, sc, pad));
                    }
                    Inflated::Capsule {
                        radius,
                        half_length,
                        parry: Capsule::new(
                            Point3::new(0.0, 0.0, -half_length),
                            Point3::new(0.0, 0.0, half_length),
                            radius,
                        ),
                    }
                }
                SHAPE_BOX => {
                    if s.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
                        return Err(FusionError::input(
                            format!("size[{i}]"),
                            format!("box half extents must be > 0, got {s:?}"),
                        ));
                    }
                    let half = [s[0] * sc + pad, s[1] * sc + pad, s[2] * sc + pad];
                    if half.iter().any(|x| !x.is_finite()) {
                        return Err(inflated_too_large(i, s, sc, pad));
                    }
                    Inflated::Cuboid {
                        half,
                        parry: Cuboid::new(Vector3::new(half[0], half[1], half[2])),
                    }
                }
                k => {
                    return Err(FusionError::input(
                        format!("kind[{i}]"),
                        format!("must be {SHAPE_CAPSULE} (capsule) or {SHAPE_BOX} (box), got {k}"),
                    ))
                }
            };
            links.push(LinkShape {
                link_from_shape: pose,
                inflated,
                gripper: gripper[i],
            });
        }
        Ok(RobotModel { links })
    }

    pub fn num_links(&self) -> usize {
        self.links.len()
    }

    /// Poses the shapes with `world_from_link` (L row-major 4x4s).
    pub fn posed(&self, world_from_link: &[f64]) -> Result<PosedRobot<'_>> {
        let l = self.links.len();
        if world_from_link.len() != 16 * l {
            return Err(FusionError::input(
                "world_from_link",
                format!(
                    "expected ({l},4,4) for the robot's {l} links, got {} values",
                    world_from_link.len()
                ),
            ));
        }
        let mut shape_from_world = Vec::with_capacity(l);
        let mut aabbs = Vec::with_capacity(l);
        let mut isometries = Vec::with_capacity(l);
        let mut union = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for (i, link) in self.links.iter().enumerate() {
            let world_from_link_i = Rigid::from_4x4(
                &world_from_link[16 * i..16 * i + 16],
                &format!("world_from_link[{i}]"),
            )?;
            let world_from_shape = world_from_link_i.compose(&link.link_from_shape);
            if world_from_shape.m.iter().flatten().any(|x| !x.is_finite()) {
                return Err(FusionError::input(
                    format!("world_from_link[{i}]"),
                    "composed with the link's shape pose, it is not finite (translations too large)",
                ));
            }
            let iso = world_from_shape.to_isometry();
            let aabb = match &link.inflated {
                Inflated::Capsule { parry, .. } => parry.aabb(&iso),
                Inflated::Cuboid { parry, .. } => parry.aabb(&iso),
            };
            // A hair of slack so rounding in the closed-form test never falls outside its own AABB.
            let lo = [aabb.mins.x - 1e-9, aabb.mins.y - 1e-9, aabb.mins.z - 1e-9];
            let hi = [aabb.maxs.x + 1e-9, aabb.maxs.y + 1e-9, aabb.maxs.z + 1e-9];
            for a in 0..3 {
                union.0[a] = union.0[a].min(lo[a]);
                union.1[a] = union.1[a].max(hi[a]);
            }
            aabbs.push((lo, hi));
            shape_from_world.push(world_from_shape.inverse());
            isometries.push(iso);
        }
        Ok(PosedRobot {
            model: self,
            shape_from_world,
            isometries,
            aabbs,
            union,
        })
    }
}

/// A shape whose size * scale + padding overflows.
fn inflated_too_large(i: usize, size: &[f64], scale: f64, padding: f64) -> FusionError {
    FusionError::input(
        format!("size[{i}]"),
        format!("{size:?} scaled by {scale} and padded by {padding} is not finite"),
    )
}

#[inline(always)]
fn in_aabb(p: [f64; 3], b: &([f64; 3], [f64; 3])) -> bool {
    p[0] >= b.0[0]
        && p[0] <= b.1[0]
        && p[1] >= b.0[1]
        && p[1] <= b.1[1]
        && p[2] >= b.0[2]
        && p[2] <= b.1[2]
}

/// Which links may contain a point, per coarse cell of a voxel grid: one bit per link (≤ 64
/// links), so most points skip the robot test with a single lookup.
#[derive(Debug, Clone, Default)]
pub struct LinkCells {
    shift: u32,
    dims: [u64; 3],
    bits: Vec<u64>,
}

impl LinkCells {
    /// Coarse cell coordinates of voxel `k` (cells are 2^shift voxels on a side).
    #[inline(always)]
    pub fn links_at(&self, k: [u64; 3]) -> u64 {
        let c = [k[0] >> self.shift, k[1] >> self.shift, k[2] >> self.shift];
        let i = c[0] + self.dims[0] * (c[1] + self.dims[1] * c[2]);
        self.bits.get(i as usize).copied().unwrap_or(0)
    }
}

impl PosedRobot<'_> {
    pub fn aabbs(&self) -> &[([f64; 3], [f64; 3])] {
        &self.aabbs
    }

    /// Rasterises the link AABBs into coarse cells of `spec` (None with more than 64 links, or
    /// when the coarse grid would exceed `voxel::DENSE_MAX_CELLS` cells: a workspace of millions
    /// of voxels per axis; callers then test every point with `classify`, the same answer).
    pub fn link_cells(
        &self,
        spec: &crate::fusion::voxel::GridSpec,
        shift: u32,
    ) -> Option<LinkCells> {
        let d = spec.dims?;
        if self.aabbs.len() > 64 || shift >= u64::BITS || d.contains(&0) {
            return None;
        }
        let dims = [
            (d[0] >> shift) + 1,
            (d[1] >> shift) + 1,
            (d[2] >> shift) + 1,
        ];
        let cells = dims[0]
            .checked_mul(dims[1])
            .and_then(|c| c.checked_mul(dims[2]))
            .filter(|c| *c <= crate::fusion::voxel::DENSE_MAX_CELLS)?;
        let mut bits = vec![0u64; cells as usize];
        let cell_of = |x: f64, a: usize| -> u64 {
            let k = crate::fusion::voxel::floor_i64((x - spec.origin[a]) * spec.inv_voxel)
                .clamp(0, d[a] as i64 - 1);
            (k as u64) >> shift
        };
        for (l, (lo, hi)) in self.aabbs.iter().enumerate() {
            let c0 = [cell_of(lo[0], 0), cell_of(lo[1], 1), cell_of(lo[2], 2)];
            let c1 = [cell_of(hi[0], 0), cell_of(hi[1], 1), cell_of(hi[2], 2)];
            for z in c0[2]..=c1[2] {
                for y in c0[1]..=c1[1] {
                    for x in c0[0]..=c1[0] {
                        bits[(x + dims[0] * (y + dims[1] * z)) as usize] |= 1 << l;
                    }
                }
            }
        }
        Some(LinkCells { shift, dims, bits })
    }

    /// `classify` restricted to the links in `mask` (from `LinkCells::links_at`).
    #[inline]
    pub fn classify_links(&self, p: [f64; 3], mut mask: u64) -> u8 {
        let mut result = OUTSIDE;
        while mask != 0 {
            let i = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            if self.inside(i, p) {
                if !self.model.links[i].gripper {
                    return IN_ARM;
                }
                result = IN_GRIPPER;
            }
        }
        result
    }

    #[inline(always)]
    fn inside(&self, i: usize, p: [f64; 3]) -> bool {
        if !in_aabb(p, &self.aabbs[i]) {
            return false;
        }
        let q = self.shape_from_world[i].apply(p);
        match &self.model.links[i].inflated {
            Inflated::Capsule {
                radius,
                half_length,
                ..
            } => {
                let dz = q[2] - q[2].clamp(-half_length, *half_length);
                q[0] * q[0] + q[1] * q[1] + dz * dz <= radius * radius
            }
            Inflated::Cuboid { half, .. } => {
                q[0].abs() <= half[0] && q[1].abs() <= half[1] && q[2].abs() <= half[2]
            }
        }
    }

    /// OUTSIDE, IN_GRIPPER or IN_ARM (arm wins), by AABB culling then closed-form tests.
    #[inline]
    pub fn classify(&self, p: [f64; 3]) -> u8 {
        if !in_aabb(p, &self.union) {
            return OUTSIDE;
        }
        let mut result = OUTSIDE;
        for (i, link) in self.model.links.iter().enumerate() {
            if self.inside(i, p) {
                if !link.gripper {
                    return IN_ARM;
                }
                result = IN_GRIPPER;
            }
        }
        result
    }

    /// The same answer through parry's exact `contains_point` (no culling); slow, for checks.
    pub fn classify_exact(&self, p: [f64; 3]) -> u8 {
        let mut result = OUTSIDE;
        let pt = Point3::new(p[0], p[1], p[2]);
        for (i, link) in self.model.links.iter().enumerate() {
            // parry's `contains_point` in two steps, so that a point that is not finite in the
            // shape's frame (NaN or inf in the world, or so far away that the transform
            // overflows) is outside: parry's point-segment projection asserts on one.
            let local = self.isometries[i].inverse_transform_point(&pt);
            if local.iter().any(|x| !x.is_finite()) {
                continue;
            }
            let inside = match &link.inflated {
                Inflated::Capsule { parry, .. } => parry.contains_local_point(&local),
                Inflated::Cuboid { parry, .. } => parry.contains_local_point(&local),
            };
            if inside {
                if !link.gripper {
                    return IN_ARM;
                }
                result = IN_GRIPPER;
            }
        }
        result
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn identity() -> Vec<f64> {
        vec![
            1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ]
    }

    fn translated(t: [f64; 3]) -> Vec<f64> {
        let mut m = identity();
        m[3] = t[0];
        m[7] = t[1];
        m[11] = t[2];
        m
    }

    fn two_links() -> RobotModel {
        // Link 0: an arm capsule r 0.05, half length 0.2 along z; link 1: a gripper box 0.02^3.
        let mut lfs = identity();
        lfs.extend(identity());
        RobotModel::new(
            &[SHAPE_CAPSULE, SHAPE_BOX],
            &lfs,
            &[0.05, 0.2, 0.0, 0.02, 0.02, 0.02],
            &[false, true],
            &[0.01, 0.01],
            &[1.0, 1.0],
        )
        .expect("valid model")
    }

    #[test]
    fn capsule_and_box_inflation() {
        let m = two_links();
        let mut poses = identity();
        poses.extend(translated([1.0, 0.0, 0.0]));
        let posed = m.posed(&poses).expect("posed");
        assert_eq!(posed.classify([0.059, 0.0, 0.0]), IN_ARM);
        assert_eq!(posed.classify([0.061, 0.0, 0.0]), OUTSIDE);
        assert_eq!(posed.classify([0.0, 0.0, 0.2 + 0.059]), IN_ARM); // cap carries the padding
        assert_eq!(posed.classify([1.029, 0.0, 0.0]), IN_GRIPPER);
        assert_eq!(posed.classify([1.031, 0.0, 0.0]), OUTSIDE);
    }

    #[test]
    fn arm_wins_over_gripper() {
        let m = two_links();
        let mut poses = identity();
        poses.extend(identity());
        let posed = m.posed(&poses).expect("posed");
        assert_eq!(posed.classify([0.0, 0.0, 0.0]), IN_ARM);
    }

    #[test]
    fn closed_form_matches_parry_exact() {
        let m = two_links();
        let (s, c) = 0.6f64.sin_cos();
        let rotated = vec![
            c, 0.0, s, 0.3, 0.0, 1.0, 0.0, -0.1, -s, 0.0, c, 0.2, 0.0, 0.0, 0.0, 1.0,
        ];
        let mut poses = rotated.clone();
        poses.extend(translated([0.35, -0.1, 0.1]));
        let posed = m.posed(&poses).expect("posed");
        let mut state = 12345u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64) / ((1u64 << 53) as f64)
        };
        let mut inside = 0;
        for _ in 0..20000 {
            let p = [0.0 + 0.6 * next(), -0.4 + 0.6 * next(), -0.2 + 0.6 * next()];
            let a = posed.classify(p);
            assert_eq!(a, posed.classify_exact(p), "point {p:?}");
            inside += (a != OUTSIDE) as usize;
        }
        assert!(inside > 100, "test must hit the shapes, got {inside}");
    }

    #[test]
    fn link_cells_agree_with_full_classify() {
        let m = two_links();
        let (s, c) = 0.6f64.sin_cos();
        let mut poses = vec![
            c, 0.0, s, 0.3, 0.0, 1.0, 0.0, -0.1, -s, 0.0, c, 0.2, 0.0, 0.0, 0.0, 1.0,
        ];
        poses.extend(translated([0.35, -0.1, 0.1]));
        let posed = m.posed(&poses).expect("posed");
        let spec =
            crate::fusion::voxel::GridSpec::for_box([0.0, -0.4, -0.2], [0.6, 0.2, 0.4], 0.01)
                .expect("spec");
        let cells = posed.link_cells(&spec, 2).expect("cells");
        let mut state = 99u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64) / ((1u64 << 53) as f64)
        };
        let mut hits = 0;
        for _ in 0..20000 {
            let p = [0.6 * next(), -0.4 + 0.6 * next(), -0.2 + 0.6 * next()];
            let k = spec.cell(p).expect("inside the grid");
            let full = posed.classify(p);
            assert_eq!(
                posed.classify_links(p, cells.links_at(k)),
                full,
                "point {p:?}"
            );
            hits += (full != OUTSIDE) as usize;
        }
        assert!(hits > 100);
    }

    #[test]
    fn half_turn_poses_keep_their_aabb() {
        // A reflection-like symmetric rotation (trace -1): a half-turn about a tilted axis.
        let n = [0.0, 20f64.to_radians().sin(), 20f64.to_radians().cos()];
        let mut pose = identity();
        for i in 0..3 {
            for j in 0..3 {
                pose[4 * i + j] = 2.0 * n[i] * n[j] - if i == j { 1.0 } else { 0.0 };
            }
        }
        let m = RobotModel::new(
            &[SHAPE_CAPSULE],
            &identity(),
            &[0.05, 0.3, 0.0],
            &[false],
            &[0.0],
            &[1.0],
        )
        .expect("model");
        let posed = m.posed(&pose).expect("posed");
        let (lo, hi) = posed.aabbs()[0];
        let half_y = 0.3 * (2.0 * n[1] * n[2]).abs() + 0.05;
        assert!(
            (hi[1] - half_y).abs() < 1e-6 && (lo[1] + half_y).abs() < 1e-6,
            "aabb {lo:?} {hi:?}"
        );
        let on_axis = [
            0.0,
            0.25 * 2.0 * n[1] * n[2],
            0.25 * (2.0 * n[2] * n[2] - 1.0),
        ];
        assert_eq!(posed.classify(on_axis), IN_ARM);
        assert_eq!(posed.classify_exact(on_axis), IN_ARM);
    }

    #[test]
    fn bad_shapes_are_rejected() {
        let e = RobotModel::new(
            &[7],
            &identity(),
            &[0.1, 0.1, 0.1],
            &[false],
            &[0.0],
            &[1.0],
        );
        assert!(matches!(e, Err(FusionError::Input { ref arg, .. }) if arg == "kind[0]"));
        let e = RobotModel::new(
            &[SHAPE_BOX],
            &identity(),
            &[0.1, -0.1, 0.1],
            &[false],
            &[0.0],
            &[1.0],
        );
        assert!(e.is_err());
        let m = two_links();
        assert!(m.posed(&identity()).is_err());
    }
}
