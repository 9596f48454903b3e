//! The whole fusion (steps 1–8) in as few passes as the semantics allow.
//!
//! Order and fusion of passes: steps 1–4 run per pixel in one pass that also computes the voxel
//! key (there is no full-resolution cloud in memory on one thread); the robot test runs per
//! point, as the reference does, but costs one AABB compare for points away from the robot.
//! With more than one thread, rows are back-projected in parallel into per-chunk buffers and
//! then accumulated in stream order, so results are identical for any thread count.
//! Steps 6–8 run on the voxels (≈10⁴ points).

use crate::fusion::dbscan::{dbscan_clean, DbscanParams};
use crate::fusion::error::{FusionError, Result};
use crate::fusion::geometry::Workspace;
use crate::fusion::labels::{LABEL_NO_MASK, LABEL_ROBOT};
use crate::fusion::robot::{PosedRobot, RobotModel, IN_ARM, IN_GRIPPER, OUTSIDE};
use crate::fusion::sample::{policy_features, sample_indices};
use crate::fusion::views::Views;
use crate::fusion::voxel::{GridSpec, Run, VoxelAccumulator};
use rayon::prelude::*;
use std::time::Instant;

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusionParams {
    pub workspace: Workspace,
    pub voxel_size: f64,
    pub dbscan: DbscanParams,
    pub max_points: usize,
}

impl FusionParams {
    pub fn new(
        workspace: Workspace,
        voxel_size: f64,
        dbscan: DbscanParams,
        max_points: usize,
    ) -> Result<FusionParams> {
        if max_points == 0 {
            return Err(FusionError::input("max_points", "must be >= 1, got 0"));
        }
        GridSpec::for_box(workspace.min, workspace.max, voxel_size)?;
        Ok(FusionParams {
            workspace,
            voxel_size,
            dbscan,
            max_points,
        })
    }
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Timings {
    pub backproject_ms: f64,
    pub voxel_ms: f64,
    pub dbscan_ms: f64,
    pub sample_ms: f64,
    pub total_ms: f64,
}

/// The fused, labelled cloud. Flat arrays: xyz (3N), rgb (3N), label (N), features (4N).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FusedCloud {
    pub xyz: Vec<f32>,
    pub rgb: Vec<u8>,
    pub label: Vec<u8>,
    pub features: Vec<f32>,
    pub centroid: [f32; 3],
    /// Points that entered the voxel grid (in the box, above the table, not on the arm).
    pub num_points: usize,
    pub num_voxels: usize,
    pub timings: Timings,
}

pub struct Fuser {
    params: FusionParams,
    robot: Option<RobotModel>,
    pool: rayon::ThreadPool,
    threads: usize,
    /// One accumulator per thread, kept between frames (their dense grids are the big buffers).
    accs: Vec<VoxelAccumulator>,
}

impl Fuser {
    /// `threads == 0` means all available cores.
    pub fn new(params: FusionParams, robot: Option<RobotModel>, threads: usize) -> Result<Fuser> {
        let threads = if threads == 0 {
            std::thread::available_parallelism().map_or(1, std::num::NonZero::get)
        } else {
            threads
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .map_err(|e| {
                FusionError::Internal(format!("cannot start {threads} fusion threads: {e}"))
            })?;
        Ok(Fuser {
            params,
            robot,
            pool,
            threads,
            accs: (0..threads).map(|_| VoxelAccumulator::default()).collect(),
        })
    }

    pub fn params(&self) -> &FusionParams {
        &self.params
    }

    pub fn threads(&self) -> usize {
        self.threads
    }

    pub fn robot(&self) -> Option<&RobotModel> {
        self.robot.as_ref()
    }

    pub fn fuse(
        &mut self,
        views: &Views<'_>,
        world_from_link: Option<&[f64]>,
        seed: u64,
    ) -> Result<FusedCloud> {
        let t0 = Instant::now();
        let posed = match (&self.robot, world_from_link) {
            (Some(r), Some(poses)) => Some(r.posed(poses)?),
            (Some(r), None) if r.num_links() > 0 => {
                return Err(FusionError::input(
                    "world_from_link",
                    format!(
                    "the fuser has a robot model of {} links, so link poses (L,4,4) are required",
                    r.num_links()
                ),
                ))
            }
            (None, Some(p)) if !p.is_empty() => {
                return Err(FusionError::input(
                    "world_from_link",
                    "given, but the fuser was built without a robot model",
                ))
            }
            _ => None,
        };
        let ws = self.params.workspace;
        let spec = GridSpec::for_box(ws.min, ws.max, self.params.voxel_size)?;

        // Steps 1–5 in one pass: each thread takes a contiguous run of rows of the K×H row stream
        // and accumulates its own voxels; merging is exact (see `voxel::Acc`).
        let rows_total = views.k * views.h;
        let per_thread = rows_total.div_ceil(self.threads).max(1);
        // Coarse cells of 4 voxels: a point's candidate links are one lookup away.
        let link_cells = posed.as_ref().and_then(|r| r.link_cells(&spec, 2));
        let posed = &posed;
        let link_cells = &link_cells;
        let counts: Vec<Result<usize>> = self.pool.install(|| {
            self.accs
                .par_iter_mut()
                .enumerate()
                .map(|(t, acc)| {
                    acc.reset(spec);
                    let (r0, r1) = (t * per_thread, ((t + 1) * per_thread).min(rows_total));
                    let mut n = 0usize;
                    // Rows of the absent label (obstacle) and colour (black) images.
                    let (no_labels, no_colours) =
                        (vec![LABEL_NO_MASK; views.w], vec![0u8; 3 * views.w]);
                    let mut r = r0;
                    while r < r1 {
                        let (view, row) = (r / views.h, r % views.h);
                        let end = (row + (r1 - r)).min(views.h);
                        views.for_each_row_in(view, row..end, Some(&ws), |pts| {
                            let labels = views.label_row(pts.start).unwrap_or(&no_labels);
                            let colours = views.rgb_row(pts.start).unwrap_or(&no_colours);
                            let mut run = Run::start(u64::MAX, 0);
                            for j in 0..pts.len() {
                                let (col, world) = (pts.col[j] as usize, pts.point(j));
                                // Every point of the pass is in the box.
                                let cell = spec.cell_in_box(world);
                                let mut label = labels[col];
                                if let Some(robot) = posed {
                                    let class = match link_cells {
                                        Some(lc) => match lc.links_at(cell) {
                                            0 => OUTSIDE,
                                            mask => robot.classify_links(world, mask),
                                        },
                                        None => robot.classify(world),
                                    };
                                    match class {
                                        IN_ARM => continue,
                                        IN_GRIPPER => label = LABEL_ROBOT,
                                        _ => {}
                                    }
                                }
                                let key = spec.linear(cell);
                                if key != run.key {
                                    acc.add_run(&run);
                                    run = Run::start(key, (pts.start + col) as u64);
                                }
                                let c = &colours[3 * col..3 * col + 3];
                                let xyz = [world[0] as f32, world[1] as f32, world[2] as f32];
                                run.push(xyz, [c[0], c[1], c[2]], label);
                                n += 1;
                            }
                            acc.add_run(&run);
                        });
                        r += end - row;
                    }
                    Ok(n)
                })
                .collect()
        });
        let mut num_points = 0usize;
        for c in counts {
            num_points += c?;
        }
        let t_bp = t0.elapsed();
        let (head, rest) = self
            .accs
            .split_first_mut()
            .ok_or_else(|| FusionError::Internal("fuser has no accumulator".into()))?;
        for other in rest.iter() {
            head.merge(other);
        }
        let voxels = head.finish();
        let t_vox = t0.elapsed();

        // Step 6 on the voxels.
        let mut label = voxels.label;
        dbscan_clean(&voxels.xyz, &mut label, self.params.dbscan)?;
        let t_db = t0.elapsed();

        // Steps 7–8.
        let num_voxels = label.len();
        let keep = sample_indices(num_voxels, self.params.max_points, seed)?;
        let mut xyz = Vec::with_capacity(3 * keep.len());
        let mut rgb = Vec::with_capacity(3 * keep.len());
        let mut out_label = Vec::with_capacity(keep.len());
        for &i in &keep {
            let i = i as usize;
            xyz.extend_from_slice(&voxels.xyz[3 * i..3 * i + 3]);
            rgb.extend_from_slice(&voxels.rgb[3 * i..3 * i + 3]);
            out_label.push(label[i]);
        }
        let (features, centroid) = policy_features(&xyz, ws.table_height);
        let t_end = t0.elapsed();
        let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
        Ok(FusedCloud {
            xyz,
            rgb,
            label: out_label,
            features,
            centroid,
            num_points,
            num_voxels,
            timings: Timings {
                backproject_ms: ms(t_bp),
                voxel_ms: ms(t_vox) - ms(t_bp),
                dbscan_ms: ms(t_db) - ms(t_vox),
                sample_ms: ms(t_end) - ms(t_db),
                total_ms: ms(t_end),
            },
        })
    }
}

/// Rows of one view per task in the standalone back-projection.
const ROWS_PER_TASK: usize = 32;

/// Flat xyz (3N), rgb (3N), label (N).
pub type FlatCloud = (Vec<f32>, Vec<u8>, Vec<u8>);

/// Steps 1 and 3 on their own: every valid pixel, no crop.
pub fn backproject_all(views: &Views<'_>, pool: &rayon::ThreadPool) -> Result<FlatCloud> {
    let chunks: Vec<FlatCloud> = pool.install(|| {
        (0..views.k)
            .flat_map(|v| (0..views.h).step_by(ROWS_PER_TASK).map(move |r| (v, r)))
            .collect::<Vec<_>>()
            .par_iter()
            .map(|&(view, r0)| {
                let (mut x, mut c, mut l) = (Vec::new(), Vec::new(), Vec::new());
                views.for_each_pixel(view, r0..(r0 + ROWS_PER_TASK).min(views.h), |i, p| {
                    x.extend([p[0] as f32, p[1] as f32, p[2] as f32]);
                    c.extend(views.rgb(i));
                    l.push(views.label(i));
                });
                (x, c, l)
            })
            .collect()
    });
    let (mut xyz, mut rgb, mut label) = (Vec::new(), Vec::new(), Vec::new());
    for (x, c, l) in chunks {
        xyz.extend(x);
        rgb.extend(c);
        label.extend(l);
    }
    Ok((xyz, rgb, label))
}

/// Step 2 on its own: true where the point is in `[min, max)` and above the table.
pub fn crop_mask(xyz: &[f32], ws: &Workspace) -> Vec<bool> {
    xyz.chunks_exact(3)
        .map(|p| ws.contains([p[0] as f64, p[1] as f64, p[2] as f64]))
        .collect()
}

/// Per point: 0 outside, 1 gripper, 2 arm.
pub fn classify_points(posed: &PosedRobot<'_>, xyz: &[f32], exact: bool) -> Vec<u8> {
    xyz.chunks_exact(3)
        .map(|p| {
            let q = [p[0] as f64, p[1] as f64, p[2] as f64];
            if exact {
                posed.classify_exact(q)
            } else {
                posed.classify(q)
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::views::Depth;

    const ID: [f64; 16] = [
        1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0., 0., 0., 1.,
    ];

    /// A camera 1 m above a table at z = 0 looking straight down, with a 10x10 cm block of label 2.
    struct TopView {
        w: usize,
        depth: Vec<u16>,
        labels: Vec<u8>,
        intrinsics: [f64; 4],
        pose: Vec<f64>,
    }

    impl TopView {
        /// The one view of this camera, with its labels, as the fuser takes it.
        fn views(&self) -> Views<'_> {
            Views::new(
                1,
                self.w,
                self.w,
                Depth::U16(&self.depth),
                None,
                &self.intrinsics,
                &self.pose,
                Some(&self.labels),
                None,
            )
            .expect("views")
        }
    }

    fn top_view(w: usize) -> TopView {
        let f = w as f64; // 90° field of view
        let c = (w as f64 - 1.0) / 2.0;
        let mut depth = vec![1000u16; w * w];
        let mut labels = vec![0u8; w * w];
        for v in 0..w {
            for u in 0..w {
                // block top at z = 0.1 (depth 0.9) under the image centre, ±5 cm
                let x = (u as f64 - c) / f * 0.9;
                let y = (v as f64 - c) / f * 0.9;
                if x.abs() < 0.05 && y.abs() < 0.05 {
                    depth[v * w + u] = 900;
                    labels[v * w + u] = 2;
                }
            }
        }
        // camera z down: world_from_camera = rot x 180°, at height 1
        let pose = vec![
            1., 0., 0., 0., 0., -1., 0., 0., 0., 0., -1., 1., 0., 0., 0., 1.,
        ];
        TopView {
            w,
            depth,
            labels,
            intrinsics: [f, f, c, c],
            pose,
        }
    }

    fn params() -> FusionParams {
        FusionParams::new(
            Workspace::new([-0.5, -0.5, -0.1], [0.5, 0.5, 0.5], 0.01).expect("ws"),
            0.01,
            DbscanParams::new(0.02, 5, 0.3).expect("db"),
            4096,
        )
        .expect("params")
    }

    #[test]
    fn table_is_removed_and_block_labelled() {
        let top = top_view(200);
        let views = top.views();
        let mut fuser = Fuser::new(params(), None, 1).expect("fuser");
        let cloud = fuser.fuse(&views, None, 0).expect("fuse");
        assert!(
            cloud.num_voxels > 50,
            "block top should give ~100 voxels, got {}",
            cloud.num_voxels
        );
        assert!(cloud.xyz.chunks_exact(3).all(|p| (p[2] - 0.1).abs() < 1e-3));
        assert!(cloud.label.iter().all(|l| *l == 2));
    }

    #[test]
    fn thread_count_does_not_change_result() {
        let top = top_view(160);
        let views = top.views();
        let a = Fuser::new(params(), None, 1)
            .expect("f")
            .fuse(&views, None, 3)
            .expect("fuse");
        let b = Fuser::new(params(), None, 3)
            .expect("f")
            .fuse(&views, None, 3)
            .expect("fuse");
        assert_eq!(
            (a.xyz, a.label, a.num_points),
            (b.xyz, b.label, b.num_points)
        );
    }

    #[test]
    fn arm_points_removed_gripper_points_labelled() {
        let top = top_view(200);
        let views = top.views();
        // A box gripper over the block's +x half, an arm box over its -x half.
        let robot = RobotModel::new(
            &[1, 1],
            &[ID, ID].concat(),
            &[0.025, 0.05, 0.02, 0.025, 0.05, 0.02],
            &[true, false],
            &[0.0, 0.0],
            &[1.0, 1.0],
        )
        .expect("robot");
        let mut links = ID.to_vec();
        links[3] = 0.025;
        links[11] = 0.1;
        let mut arm = ID.to_vec();
        arm[3] = -0.025;
        arm[11] = 0.1;
        links.extend(arm);
        let mut fuser = Fuser::new(params(), Some(robot), 1).expect("fuser");
        let cloud = fuser.fuse(&views, Some(&links), 0).expect("fuse");
        let xs: Vec<f32> = cloud.xyz.chunks_exact(3).map(|p| p[0]).collect();
        assert!(xs.iter().all(|x| *x > -0.001), "arm half must be gone");
        assert!(
            cloud.label.iter().all(|l| *l == 1),
            "gripper half is robot: {:?}",
            cloud.label
        );
        assert!(
            fuser.fuse(&views, None, 0).is_err(),
            "link poses are required with a robot"
        );
    }

    #[test]
    fn empty_box_gives_empty_cloud() {
        let top = top_view(50);
        let views = top.views();
        let far = FusionParams::new(
            Workspace::new([5.0, 5.0, 5.0], [6.0, 6.0, 6.0], 0.0).expect("ws"),
            0.01,
            DbscanParams::new(0.02, 5, 0.3).expect("db"),
            4096,
        )
        .expect("params");
        let cloud = Fuser::new(far, None, 1)
            .expect("f")
            .fuse(&views, None, 0)
            .expect("fuse");
        assert!(cloud.xyz.is_empty() && cloud.label.is_empty() && cloud.centroid == [0.0; 3]);
    }
}
