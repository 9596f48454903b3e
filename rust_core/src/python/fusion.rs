//! Bindings of the fusion stages (`crate::fusion`): `Fuser` (the whole pipeline with its buffers),
//! `RobotModel` (the self-filter's shapes) and one function per step for tests and tools.

use numpy::ndarray::Array3;
use numpy::{IntoPyArray, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyTuple};

use super::convert::{describe, flat};
use super::errors::Domain;
use crate::fusion::dbscan::{self, DbscanParams};
use crate::fusion::geometry::Workspace;
use crate::fusion::labels;
use crate::fusion::pipeline::{self, FusedCloud, FusionParams};
use crate::fusion::robot::{self, RobotModel as CoreRobot};
use crate::fusion::sample;
use crate::fusion::views::{Depth, Views};
use crate::fusion::voxel;

/// Bad values raise gondola_rt.errors.FusionError.
const ARGS: Domain = Domain::Fusion;

struct ViewArrays<'py> {
    k: usize,
    h: usize,
    w: usize,
    depth_u16: Option<PyReadonlyArrayDyn<'py, u16>>,
    depth_f32: Option<PyReadonlyArrayDyn<'py, f32>>,
    depth_scale: Option<Vec<f64>>,
    intrinsics: Vec<f64>,
    world_from_camera: Vec<f64>,
    labels: Option<PyReadonlyArrayDyn<'py, u8>>,
    rgb: Option<PyReadonlyArrayDyn<'py, u8>>,
}

impl<'py> ViewArrays<'py> {
    fn extract(
        depth: &Bound<'py, PyAny>,
        intrinsics: &Bound<'py, PyAny>,
        world_from_camera: &Bound<'py, PyAny>,
        labels: Option<&Bound<'py, PyAny>>,
        rgb: Option<&Bound<'py, PyAny>>,
        depth_scale: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<ViewArrays<'py>> {
        let form = "(K,H,W) uint16 or float32 depth";
        let (depth_u16, depth_f32, shape) = if depth.cast::<PyArrayDyn<u16>>().is_ok() {
            let d = ARGS.borrow::<u16>(depth, "depth", 3, form)?;
            let s = d.shape().to_vec();
            (Some(d), None, s)
        } else if depth.cast::<PyArrayDyn<f32>>().is_ok() {
            let d = ARGS.borrow::<f32>(depth, "depth", 3, form)?;
            let s = d.shape().to_vec();
            (None, Some(d), s)
        } else {
            return Err(PyTypeError::new_err(format!(
                "depth: expected {form}, got {}",
                describe(depth)
            )));
        };
        let (k, h, w) = (shape[0], shape[1], shape[2]);
        if k == 0 {
            return Err(ARGS.value_error("depth: needs at least one view (K >= 1), got K = 0"));
        }
        let intr = ARGS.floats(
            intrinsics,
            "intrinsics",
            &[Some(k), Some(4)],
            &format!("({k},4) fx fy cx cy"),
        )?;
        let poses = ARGS.poses(world_from_camera, "world_from_camera", k)?;
        let labels = match labels {
            Some(l) => {
                Some(ARGS.borrow_exact::<u8>(l, "labels", &[k, h, w], "uint8", "like depth")?)
            }
            None => None,
        };
        let rgb = match rgb {
            Some(c) => {
                Some(ARGS.borrow_exact::<u8>(c, "rgb", &[k, h, w, 3], "uint8", "like depth")?)
            }
            None => None,
        };
        let depth_scale = match depth_scale {
            Some(s) => Some(ARGS.floats(
                s,
                "depth_scale",
                &[Some(k)],
                &format!("({k},) per-view scale"),
            )?),
            None => None,
        };
        Ok(ViewArrays {
            k,
            h,
            w,
            depth_u16,
            depth_f32,
            depth_scale,
            intrinsics: intr,
            world_from_camera: poses,
            labels,
            rgb,
        })
    }

    fn views(&self) -> PyResult<Views<'_>> {
        let depth = match (&self.depth_u16, &self.depth_f32) {
            (Some(d), _) => Depth::U16(d.as_slice()?),
            (None, Some(d)) => Depth::F32(d.as_slice()?),
            (None, None) => return Err(ARGS.value_error("depth array lost")),
        };
        let labels = match &self.labels {
            Some(l) => Some(l.as_slice()?),
            None => None,
        };
        let rgb = match &self.rgb {
            Some(c) => Some(c.as_slice()?),
            None => None,
        };
        Ok(Views::new(
            self.k,
            self.h,
            self.w,
            depth,
            self.depth_scale.as_deref(),
            &self.intrinsics,
            &self.world_from_camera,
            labels,
            rgb,
        )?)
    }
}

fn cloud_dict(py: Python<'_>, c: FusedCloud) -> PyResult<Bound<'_, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("xyz", ARGS.rows(py, c.xyz, 3)?)?;
    d.set_item("rgb", ARGS.rows(py, c.rgb, 3)?)?;
    d.set_item("label", flat(py, c.label))?;
    d.set_item("features", ARGS.rows(py, c.features, 4)?)?;
    d.set_item("centroid", flat(py, c.centroid.to_vec()))?;
    d.set_item("num_points", c.num_points)?;
    d.set_item("num_voxels", c.num_voxels)?;
    let t = PyDict::new(py);
    t.set_item("backproject", c.timings.backproject_ms)?;
    t.set_item("voxel", c.timings.voxel_ms)?;
    t.set_item("dbscan", c.timings.dbscan_ms)?;
    t.set_item("sample", c.timings.sample_ms)?;
    t.set_item("total", c.timings.total_ms)?;
    d.set_item("timings_ms", t)?;
    Ok(d)
}

#[pyclass(name = "RobotModel", module = "gondola_rt._core", frozen)]
struct PyRobotModel {
    inner: CoreRobot,
}

#[pymethods]
impl PyRobotModel {
    #[new]
    fn new(
        kind: &Bound<'_, PyAny>,
        link_from_shape: &Bound<'_, PyAny>,
        size: &Bound<'_, PyAny>,
        gripper: &Bound<'_, PyAny>,
        padding: &Bound<'_, PyAny>,
        scale: &Bound<'_, PyAny>,
    ) -> PyResult<Self> {
        let kind = ARGS.borrow::<u8>(kind, "kind", 1, "(L,) uint8")?;
        let l = kind.len();
        let gripper = ARGS.borrow::<bool>(gripper, "gripper", 1, "(L,) bool")?;
        let lfs = ARGS.poses(link_from_shape, "link_from_shape", l)?;
        let size = ARGS.floats(size, "size", &[Some(l), Some(3)], &format!("({l},3)"))?;
        let padding = ARGS.floats(padding, "padding", &[Some(l)], &format!("({l},)"))?;
        let scale = ARGS.floats(scale, "scale", &[Some(l)], &format!("({l},)"))?;
        if gripper.len() != l {
            return Err(ARGS.value_error(format!(
                "gripper: expected ({l},) bool, got {:?}",
                gripper.shape()
            )));
        }
        let inner = CoreRobot::new(
            kind.as_slice()?,
            &lfs,
            &size,
            gripper.as_slice()?,
            &padding,
            &scale,
        )?;
        Ok(PyRobotModel { inner })
    }

    #[getter]
    fn num_links(&self) -> usize {
        self.inner.num_links()
    }

    fn world_aabbs<'py>(
        &self,
        py: Python<'py>,
        world_from_link: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let l = self.inner.num_links();
        let poses = ARGS.poses(world_from_link, "world_from_link", l)?;
        let posed = self.inner.posed(&poses)?;
        let v: Vec<f64> = posed
            .aabbs()
            .iter()
            .flat_map(|(lo, hi)| lo.iter().chain(hi.iter()).copied())
            .collect();
        let a =
            Array3::from_shape_vec((l, 2, 3), v).map_err(|e| ARGS.value_error(e.to_string()))?;
        Ok(a.into_pyarray(py).into_any())
    }

    fn classify<'py>(
        &self,
        py: Python<'py>,
        xyz: &Bound<'py, PyAny>,
        world_from_link: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.classify_impl(py, xyz, world_from_link, false)
    }

    fn contains_exact<'py>(
        &self,
        py: Python<'py>,
        xyz: &Bound<'py, PyAny>,
        world_from_link: &Bound<'py, PyAny>,
    ) -> PyResult<Bound<'py, PyAny>> {
        self.classify_impl(py, xyz, world_from_link, true)
    }
}

impl PyRobotModel {
    fn classify_impl<'py>(
        &self,
        py: Python<'py>,
        xyz: &Bound<'py, PyAny>,
        world_from_link: &Bound<'py, PyAny>,
        exact: bool,
    ) -> PyResult<Bound<'py, PyAny>> {
        let l = self.inner.num_links();
        let poses = ARGS.poses(world_from_link, "world_from_link", l)?;
        let pts = ARGS.points(xyz, "xyz")?;
        let pts = pts.as_slice()?;
        let posed = self.inner.posed(&poses)?;
        let out = py.detach(|| pipeline::classify_points(&posed, pts, exact));
        Ok(flat(py, out))
    }
}

#[pyclass(name = "Fuser", module = "gondola_rt._core")]
struct PyFuser {
    inner: pipeline::Fuser,
}

#[pymethods]
impl PyFuser {
    #[new]
    #[pyo3(signature = (workspace_min, workspace_max, table_height, voxel_size=None, dbscan_eps=None,
        dbscan_min_points=None, dbscan_keep_ratio=None, max_points=None, num_threads=None, robot=None))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        workspace_min: &Bound<'_, PyAny>,
        workspace_max: &Bound<'_, PyAny>,
        table_height: &Bound<'_, PyAny>,
        voxel_size: Option<&Bound<'_, PyAny>>,
        dbscan_eps: Option<&Bound<'_, PyAny>>,
        dbscan_min_points: Option<&Bound<'_, PyAny>>,
        dbscan_keep_ratio: Option<&Bound<'_, PyAny>>,
        max_points: Option<&Bound<'_, PyAny>>,
        num_threads: Option<&Bound<'_, PyAny>>,
        robot: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Self> {
        let ws = Workspace::new(
            ARGS.vec3(workspace_min, "workspace_min")?,
            ARGS.vec3(workspace_max, "workspace_max")?,
            ARGS.real(Some(table_height), "table_height", 0.0)?,
        )?;
        let db = DbscanParams::new(
            ARGS.real(dbscan_eps, "dbscan_eps", 0.02)?,
            ARGS.size(dbscan_min_points, "dbscan_min_points", 5)?,
            ARGS.real(dbscan_keep_ratio, "dbscan_keep_ratio", 0.3)?,
        )?;
        let params = FusionParams::new(
            ws,
            ARGS.real(voxel_size, "voxel_size", 0.01)?,
            db,
            ARGS.size(max_points, "max_points", 4096)?,
        )?;
        let robot = match robot {
            Some(r) if !r.is_none() => Some(
                r.cast::<PyRobotModel>()
                    .map_err(|_| {
                        PyTypeError::new_err(format!(
                            "robot: expected a gondola_rt._core.RobotModel, got {}",
                            describe(r)
                        ))
                    })?
                    .get()
                    .inner
                    .clone(),
            ),
            _ => None,
        };
        let inner = pipeline::Fuser::new(params, robot, ARGS.size(num_threads, "num_threads", 0)?)?;
        Ok(PyFuser { inner })
    }

    #[getter]
    fn num_threads(&self) -> usize {
        self.inner.threads()
    }

    #[pyo3(signature = (depth, intrinsics, world_from_camera, labels=None, rgb=None, depth_scale=None, world_from_link=None, seed=None))]
    #[allow(clippy::too_many_arguments)]
    fn fuse<'py>(
        &mut self,
        py: Python<'py>,
        depth: &Bound<'py, PyAny>,
        intrinsics: &Bound<'py, PyAny>,
        world_from_camera: &Bound<'py, PyAny>,
        labels: Option<&Bound<'py, PyAny>>,
        rgb: Option<&Bound<'py, PyAny>>,
        depth_scale: Option<&Bound<'py, PyAny>>,
        world_from_link: Option<&Bound<'py, PyAny>>,
        seed: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let seed = ARGS.count(seed, "seed", 0)?;
        let arrays = ViewArrays::extract(
            depth,
            intrinsics,
            world_from_camera,
            labels,
            rgb,
            depth_scale,
        )?;
        let views = arrays.views()?;
        let links = match world_from_link {
            Some(p) => {
                let l = self
                    .inner
                    .robot()
                    .map_or(0, super::super::fusion::robot::RobotModel::num_links);
                Some(ARGS.floats(
                    p,
                    "world_from_link",
                    &[Some(l), Some(4), Some(4)],
                    &format!("({l},4,4) for the robot's {l} links"),
                )?)
            }
            None => None,
        };
        let inner = &mut self.inner;
        let cloud = py.detach(|| inner.fuse(&views, links.as_deref(), seed))?;
        cloud_dict(py, cloud)
    }
}

#[pyfunction]
#[pyo3(signature = (depth, intrinsics, world_from_camera, labels=None, rgb=None, depth_scale=None, num_threads=None))]
#[allow(clippy::too_many_arguments)]
fn backproject<'py>(
    py: Python<'py>,
    depth: &Bound<'py, PyAny>,
    intrinsics: &Bound<'py, PyAny>,
    world_from_camera: &Bound<'py, PyAny>,
    labels: Option<&Bound<'py, PyAny>>,
    rgb: Option<&Bound<'py, PyAny>>,
    depth_scale: Option<&Bound<'py, PyAny>>,
    num_threads: Option<&Bound<'py, PyAny>>,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let num_threads = ARGS.size(num_threads, "num_threads", 0)?;
    let arrays = ViewArrays::extract(
        depth,
        intrinsics,
        world_from_camera,
        labels,
        rgb,
        depth_scale,
    )?;
    let views = arrays.views()?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(num_threads)
        .build()
        .map_err(|e| ARGS.value_error(format!("cannot start threads: {e}")))?;
    let (xyz, rgb, label) = py.detach(|| pipeline::backproject_all(&views, &pool))?;
    Ok((
        ARGS.rows(py, xyz, 3)?,
        ARGS.rows(py, rgb, 3)?,
        flat(py, label),
    ))
}

#[pyfunction]
fn crop_mask<'py>(
    py: Python<'py>,
    xyz: &Bound<'py, PyAny>,
    workspace_min: &Bound<'py, PyAny>,
    workspace_max: &Bound<'py, PyAny>,
    table_height: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let ws = Workspace::new(
        ARGS.vec3(workspace_min, "workspace_min")?,
        ARGS.vec3(workspace_max, "workspace_max")?,
        ARGS.real(Some(table_height), "table_height", 0.0)?,
    )?;
    let pts = ARGS.points(xyz, "xyz")?;
    let pts = pts.as_slice()?;
    let mask = py.detach(|| pipeline::crop_mask(pts, &ws));
    Ok(flat(py, mask))
}

#[pyfunction]
fn voxel_downsample<'py>(
    py: Python<'py>,
    xyz: &Bound<'py, PyAny>,
    rgb: &Bound<'py, PyAny>,
    label: &Bound<'py, PyAny>,
    voxel_size: &Bound<'py, PyAny>,
    origin: &Bound<'py, PyAny>,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let voxel_size = ARGS.real(Some(voxel_size), "voxel_size", 0.0)?;
    let origin = ARGS.vec3(origin, "origin")?;
    let pts = ARGS.points(xyz, "xyz")?;
    let pts = pts.as_slice()?;
    let n = pts.len() / 3;
    let colours = ARGS.borrow::<u8>(rgb, "rgb", 2, &format!("({n},3) uint8"))?;
    let labels = ARGS.borrow::<u8>(label, "label", 1, &format!("({n},) uint8"))?;
    if colours.shape() != [n, 3] || labels.shape() != [n] {
        return Err(ARGS.value_error(format!(
            "rgb/label: expected ({n},3) and ({n},) to match xyz, got {:?} and {:?}",
            colours.shape(),
            labels.shape()
        )));
    }
    let (c, l) = (colours.as_slice()?, labels.as_slice()?);
    let v = py.detach(|| voxel::voxel_downsample(pts, c, l, voxel_size, origin))?;
    Ok((
        ARGS.rows(py, v.xyz, 3)?,
        ARGS.rows(py, v.rgb, 3)?,
        flat(py, v.label),
    ))
}

#[pyfunction]
#[pyo3(signature = (xyz, label, eps=None, min_points=None, keep_ratio=None))]
fn dbscan_clean<'py>(
    py: Python<'py>,
    xyz: &Bound<'py, PyAny>,
    label: &Bound<'py, PyAny>,
    eps: Option<&Bound<'py, PyAny>>,
    min_points: Option<&Bound<'py, PyAny>>,
    keep_ratio: Option<&Bound<'py, PyAny>>,
) -> PyResult<Bound<'py, PyAny>> {
    let params = DbscanParams::new(
        ARGS.real(eps, "eps", 0.02)?,
        ARGS.size(min_points, "min_points", 5)?,
        ARGS.real(keep_ratio, "keep_ratio", 0.3)?,
    )?;
    let pts = ARGS.points(xyz, "xyz")?;
    let pts = pts.as_slice()?;
    let n = pts.len() / 3;
    let labels = ARGS.borrow_exact::<u8>(label, "label", &[n], "uint8", "to match xyz")?;
    let mut out = labels.as_slice()?.to_vec();
    py.detach(|| dbscan::dbscan_clean(pts, &mut out, params))?;
    Ok(flat(py, out))
}

#[pyfunction]
fn sample_indices<'py>(
    py: Python<'py>,
    n: &Bound<'py, PyAny>,
    max_points: &Bound<'py, PyAny>,
    seed: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyAny>> {
    let (n, max_points, seed) = (
        ARGS.size(Some(n), "n", 0)?,
        ARGS.size(Some(max_points), "max_points", 0)?,
        ARGS.count(Some(seed), "seed", 0)?,
    );
    if max_points == 0 {
        return Err(ARGS.value_error("max_points: must be >= 1, got 0"));
    }
    if n > u32::MAX as usize {
        return Err(ARGS.value_error(format!("n: at most {} points, got {n}", u32::MAX)));
    }
    Ok(flat(py, sample::sample_indices(n, max_points, seed)?))
}

#[pyfunction]
fn policy_features<'py>(
    py: Python<'py>,
    xyz: &Bound<'py, PyAny>,
    table_height: &Bound<'py, PyAny>,
) -> PyResult<(Bound<'py, PyAny>, Bound<'py, PyAny>)> {
    let table_height = ARGS.real(Some(table_height), "table_height", 0.0)?;
    if !table_height.is_finite() {
        return Err(ARGS.value_error(format!("table_height: must be finite, got {table_height}")));
    }
    let pts = ARGS.points(xyz, "xyz")?;
    let pts = pts.as_slice()?;
    let (f, c) = sample::policy_features(pts, table_height);
    Ok((ARGS.rows(py, f, 4)?, flat(py, c.to_vec())))
}

/// Run only the portable fusion pixel pass (true) or the widest this CPU has (false, the default).
#[pyfunction]
fn set_portable_fusion(on: bool) {
    crate::fusion::simd::set_portable_only(on);
}

/// The instruction set the fusion pixel pass runs on here: "avx512f", "avx2" or "portable".
#[pyfunction]
fn fusion_isa() -> &'static str {
    crate::fusion::simd::isa().name()
}

/// Adds the fusion classes, functions and constants to the module.
pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("SHAPE_CAPSULE", robot::SHAPE_CAPSULE)?;
    m.add("SHAPE_BOX", robot::SHAPE_BOX)?;
    let names = PyDict::new(m.py());
    for (name, value) in labels::LABELS {
        names.set_item(name, value)?;
    }
    m.add("LABELS", names)?;
    m.add("IMAGE_LABELS", PyTuple::new(m.py(), labels::IMAGE_LABELS)?)?;
    m.add_class::<PyRobotModel>()?;
    m.add_class::<PyFuser>()?;
    m.add_function(wrap_pyfunction!(backproject, m)?)?;
    m.add_function(wrap_pyfunction!(crop_mask, m)?)?;
    m.add_function(wrap_pyfunction!(voxel_downsample, m)?)?;
    m.add_function(wrap_pyfunction!(dbscan_clean, m)?)?;
    m.add_function(wrap_pyfunction!(sample_indices, m)?)?;
    m.add_function(wrap_pyfunction!(policy_features, m)?)?;
    m.add_function(wrap_pyfunction!(set_portable_fusion, m)?)?;
    m.add_function(wrap_pyfunction!(fusion_isa, m)?)?;
    Ok(())
}
