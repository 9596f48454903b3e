//! Bindings of the int4 kernels' switches (`crate::int4`): the kernels themselves run inside
//! onnxruntime as custom ops (`crate::ort_op`), not through Python.

use pyo3::prelude::*;

/// Whether the int4 decode kernels (`gondola.cpu::MatMulQ4`, `DecodeLayerQ4`, `DecodeHeadQ4`) run their AVX-512 VNNI path here.
#[pyfunction]
fn q4_fast_path() -> bool {
    crate::int4::q4_matmul::fast_path_available()
}

/// Run only the portable int4 kernels (true) or the fastest this CPU has (false, the default).
#[pyfunction]
fn set_portable_kernels(on: bool) {
    crate::int4::q4_matmul::set_portable_only(on);
}

/// Adds the kernel switches to the module.
pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(q4_fast_path, m)?)?;
    m.add_function(wrap_pyfunction!(set_portable_kernels, m)?)?;
    Ok(())
}
