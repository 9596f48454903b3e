//! Binding of the PTv3 index computation (`crate::ptv3`, docs/policy.md §2): `ptv3_indices`
//! returns the policy graph's index inputs keyed by their graph names.

use pyo3::prelude::*;
use pyo3::types::PyDict;

use super::convert::flat;
use super::errors::Domain;
use crate::ptv3::{self, Order, Ptv3Params};

/// Bad values raise gondola_rt.errors.PolicyError.
const ARGS: Domain = Domain::Policy;

#[pyfunction]
#[pyo3(signature = (coord, orders, patch_size, grid_size=None, stem_kernel=None, kernel=None, dense_conv=false, debug=false))]
#[allow(clippy::too_many_arguments)]
fn ptv3_indices<'py>(
    py: Python<'py>,
    coord: &Bound<'py, PyAny>,
    orders: &Bound<'py, PyAny>,
    patch_size: &Bound<'py, PyAny>,
    grid_size: Option<&Bound<'py, PyAny>>,
    stem_kernel: Option<&Bound<'py, PyAny>>,
    kernel: Option<&Bound<'py, PyAny>>,
    dense_conv: bool,
    debug: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let grid_size = ARGS.real(grid_size, "grid_size", 0.01)? as f32;
    let stem_kernel = ARGS.size(stem_kernel, "stem_kernel", 5)?;
    let kernel = ARGS.size(kernel, "kernel", 3)?;
    let orders: Vec<Order> = ARGS
        .int_list(orders, "orders")?
        .into_iter()
        .enumerate()
        .map(|(s, v)| Order::from_index(s, v))
        .collect::<Result<_, _>>()?;
    let patch_size: Vec<usize> = ARGS
        .int_list(patch_size, "patch_size")?
        .into_iter()
        .enumerate()
        .map(|(s, v)| {
            usize::try_from(v)
                .map_err(|_| ARGS.value_error(format!("patch_size[{s}]: must be >= 1, got {v}")))
        })
        .collect::<PyResult<_>>()?;
    let pts = ARGS.points(coord, "coord")?;
    let pts = pts.as_slice()?;
    let params = Ptv3Params {
        grid_size,
        patch_size,
        stem_kernel,
        kernel,
    };
    let idx = py.detach(|| ptv3::ptv3_indices(pts, &orders, &params))?;

    let d = PyDict::new(py);
    let k3 = kernel * kernel * kernel;
    d.set_item("stem_nbr", ARGS.rows(py, idx.stem, stem_kernel.pow(3))?)?;
    d.set_item(
        "vox_members",
        ARGS.rows(py, idx.vox_members, idx.vox_width)?,
    )?;
    for (s, st) in idx.stages.into_iter().enumerate() {
        // the dense table only on request (the torch definition's input, tests): the graph reads
        // the rule book
        if dense_conv || debug {
            d.set_item(
                format!("conv{s}"),
                ARGS.rows(py, st.rules.dense(st.n, st.conv_none), k3)?,
            )?;
        }
        d.set_item(format!("conv_in{s}"), flat(py, st.rules.input))?;
        d.set_item(format!("conv_out{s}"), flat(py, st.rules.output))?;
        d.set_item(format!("conv_off{s}"), flat(py, st.rules.off))?;
        d.set_item(format!("attn{s}"), ARGS.rows(py, st.attn, st.patch)?)?;
        d.set_item(format!("attn_inv{s}"), flat(py, st.attn_inv))?;
        if s > 0 {
            d.set_item(format!("pool{s}"), ARGS.rows(py, st.pool, st.pool_width)?)?;
            d.set_item(format!("unpool{s}"), flat(py, st.unpool))?;
        }
        if debug {
            let grid: Vec<i64> = st
                .grid
                .iter()
                .flat_map(|g| g.iter().map(|&v| i64::from(v)))
                .collect();
            d.set_item(format!("grid{s}"), ARGS.rows(py, grid, 3)?)?;
            let codes: Vec<i64> = st.codes.concat();
            d.set_item(format!("codes{s}"), ARGS.rows(py, codes, st.n)?)?;
            d.set_item(format!("order{s}"), flat(py, st.order))?;
            d.set_item(format!("depth{s}"), st.depth)?;
        }
    }
    Ok(d)
}

/// Adds `ptv3_indices` to the module.
pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(ptv3_indices, m)?)?;
    Ok(())
}
