//! numpy and Python-object conversions shared by every binding: each checks dtype, rank, shape
//! and contiguity and names the argument in its error, so a binding states what it takes in one
//! line per argument. Arrays are borrowed, not copied, except the small float arrays (poses,
//! intrinsics), which are copied to f64 whatever their float type.

use numpy::ndarray::Array2;
use numpy::{IntoPyArray, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::PyTypeError;
use pyo3::prelude::*;

use super::errors::Domain;

pub(super) fn describe(obj: &Bound<'_, PyAny>) -> String {
    match (obj.getattr("dtype"), obj.getattr("shape")) {
        (Ok(d), Ok(s)) => format!("{d} array of shape {s}"),
        _ => obj
            .get_type()
            .name()
            .map_or_else(|_| "object".into(), |n| n.to_string()),
    }
}

pub(super) fn flat<T: numpy::Element>(py: Python<'_>, v: Vec<T>) -> Bound<'_, PyAny> {
    v.into_pyarray(py).into_any()
}

// Scalar arguments arrive as Python objects so that a bad one gets an error naming it
// (pyo3's own conversion errors do not). A bad value raises the domain's class, a bad type
// a TypeError.
impl Domain {
    /// A borrowed numpy array of exactly dtype T and the given ndim, C-contiguous.
    pub(super) fn borrow<'py, T: numpy::Element>(
        self,
        obj: &Bound<'py, PyAny>,
        arg: &str,
        ndim: usize,
        form: &str,
    ) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
        let arr = obj.cast::<PyArrayDyn<T>>().map_err(|_| {
            PyTypeError::new_err(format!("{arg}: expected {form}, got {}", describe(obj)))
        })?;
        if arr.ndim() != ndim {
            return Err(self.value_error(format!(
                "{arg}: expected {form}, got shape {:?}",
                arr.shape()
            )));
        }
        let ro = arr
            .try_readonly()
            .map_err(|e| self.value_error(format!("{arg}: {e}")))?;
        if !ro.is_c_contiguous() {
            return Err(self.value_error(format!(
                "{arg}: must be C-contiguous (use np.ascontiguousarray)"
            )));
        }
        Ok(ro)
    }

    /// A small float array (float64 or float32) copied to f64, with its shape checked.
    pub(super) fn floats(
        self,
        obj: &Bound<'_, PyAny>,
        arg: &str,
        shape: &[Option<usize>],
        form: &str,
    ) -> PyResult<Vec<f64>> {
        let (data, dims): (Vec<f64>, Vec<usize>) = if let Ok(a) = obj.cast::<PyArrayDyn<f64>>() {
            let ro = a.readonly();
            (ro.as_array().iter().copied().collect(), a.shape().to_vec())
        } else if let Ok(a) = obj.cast::<PyArrayDyn<f32>>() {
            let ro = a.readonly();
            (
                ro.as_array().iter().map(|x| *x as f64).collect(),
                a.shape().to_vec(),
            )
        } else {
            return Err(PyTypeError::new_err(format!(
                "{arg}: expected {form} float64 array, got {}",
                describe(obj)
            )));
        };
        let ok = dims.len() == shape.len()
            && dims
                .iter()
                .zip(shape)
                .all(|(d, s)| s.is_none_or(|s| s == *d));
        if !ok {
            return Err(self.value_error(format!("{arg}: expected {form}, got shape {dims:?}")));
        }
        Ok(data)
    }

    // Only TypeErrors (any float is a value): a method all the same, so every argument reads
    // `ARGS.<kind>(..)`.
    #[allow(clippy::unused_self)]
    pub(super) fn real(
        self,
        obj: Option<&Bound<'_, PyAny>>,
        arg: &str,
        default: f64,
    ) -> PyResult<f64> {
        match obj {
            None => Ok(default),
            Some(o) if o.is_instance_of::<pyo3::types::PyBool>() => Err(PyTypeError::new_err(
                format!("{arg}: expected a real number, got a bool"),
            )),
            Some(o) => o.extract::<f64>().map_err(|_| {
                PyTypeError::new_err(format!(
                    "{arg}: expected a real number, got {}",
                    describe(o)
                ))
            }),
        }
    }

    pub(super) fn count(
        self,
        obj: Option<&Bound<'_, PyAny>>,
        arg: &str,
        default: u64,
    ) -> PyResult<u64> {
        let Some(o) = obj else { return Ok(default) };
        if o.is_instance_of::<pyo3::types::PyBool>() {
            return Err(PyTypeError::new_err(format!(
                "{arg}: expected a non-negative integer, got a bool"
            )));
        }
        let v: i128 = o.extract().map_err(|_| {
            PyTypeError::new_err(format!(
                "{arg}: expected a non-negative integer, got {}",
                describe(o)
            ))
        })?;
        u64::try_from(v).map_err(|_| {
            self.value_error(format!("{arg}: expected an integer in [0, 2^64), got {v}"))
        })
    }

    pub(super) fn size(
        self,
        obj: Option<&Bound<'_, PyAny>>,
        arg: &str,
        default: usize,
    ) -> PyResult<usize> {
        let v = self.count(obj, arg, default as u64)?;
        usize::try_from(v).map_err(|_| self.value_error(format!("{arg}: {v} is too large")))
    }

    pub(super) fn vec3(self, obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<[f64; 3]> {
        let bad = || {
            PyTypeError::new_err(format!(
                "{arg}: expected 3 numbers (x, y, z), got {}",
                describe(obj)
            ))
        };
        let v: Vec<f64> = obj.extract().map_err(|_| bad())?;
        match v.as_slice() {
            [x, y, z] => Ok([*x, *y, *z]),
            _ => Err(self.value_error(format!(
                "{arg}: expected 3 numbers (x, y, z), got {}",
                v.len()
            ))),
        }
    }

    // Only TypeErrors, as `real`.
    #[allow(clippy::unused_self)]
    pub(super) fn int_list(self, obj: &Bound<'_, PyAny>, arg: &str) -> PyResult<Vec<i64>> {
        let bad = || {
            PyTypeError::new_err(format!(
                "{arg}: expected a sequence of integers, got {}",
                describe(obj)
            ))
        };
        if obj.is_instance_of::<pyo3::types::PyString>() {
            return Err(bad());
        }
        let items: Vec<Bound<'_, PyAny>> = obj
            .try_iter()
            .map_err(|_| bad())?
            .collect::<PyResult<_>>()?;
        items
            .iter()
            .map(|o| {
                if o.is_instance_of::<pyo3::types::PyBool>() {
                    return Err(bad());
                }
                o.extract::<i64>().map_err(|_| bad())
            })
            .collect()
    }

    pub(super) fn rows<T: numpy::Element>(
        self,
        py: Python<'_>,
        v: Vec<T>,
        cols: usize,
    ) -> PyResult<Bound<'_, PyAny>> {
        let n = v.len().checked_div(cols).unwrap_or(0);
        let a =
            Array2::from_shape_vec((n, cols), v).map_err(|e| self.value_error(e.to_string()))?;
        Ok(a.into_pyarray(py).into_any())
    }

    /// A C-contiguous (N,3) float32 point array (`xyz`, `coord`), borrowed; its `as_slice` is
    /// N x,y,z triples.
    pub(super) fn points<'py>(
        self,
        obj: &Bound<'py, PyAny>,
        arg: &str,
    ) -> PyResult<PyReadonlyArrayDyn<'py, f32>> {
        let a = self.borrow::<f32>(obj, arg, 2, "(N,3) float32")?;
        if a.shape()[1] != 3 {
            return Err(self.value_error(format!(
                "{arg}: expected (N,3) float32, got shape {:?}",
                a.shape()
            )));
        }
        Ok(a)
    }

    /// `borrow` of an array whose whole shape another argument fixes; `dtype` names its element
    /// type, `like` that argument ("like depth", "to match xyz").
    pub(super) fn borrow_exact<'py, T: numpy::Element>(
        self,
        obj: &Bound<'py, PyAny>,
        arg: &str,
        shape: &[usize],
        dtype: &str,
        like: &str,
    ) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
        let dims: Vec<String> = shape.iter().map(ToString::to_string).collect();
        let dims = if dims.len() == 1 {
            format!("({},)", dims[0])
        } else {
            format!("({})", dims.join(","))
        };
        let a = self.borrow::<T>(obj, arg, shape.len(), &format!("{dims} {dtype}"))?;
        if a.shape() != shape {
            return Err(self.value_error(format!(
                "{arg}: expected {dims} {like}, got {:?}",
                a.shape()
            )));
        }
        Ok(a)
    }

    /// `n` 4x4 transforms (`world_from_camera`, `world_from_link`, ...) as 16 f64 each, row-major.
    pub(super) fn poses(self, obj: &Bound<'_, PyAny>, arg: &str, n: usize) -> PyResult<Vec<f64>> {
        self.floats(
            obj,
            arg,
            &[Some(n), Some(4), Some(4)],
            &format!("({n},4,4)"),
        )
    }
}
