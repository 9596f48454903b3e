//! PyO3 bindings (`gondola_rt._core`), one module per domain: `fusion`, `ptv3`, `int4`; the
//! argument conversions they share are in `convert`. Arguments are checked with errors that name
//! them, the GIL is released around the work, and outputs move into numpy arrays without copying.

mod convert;
mod errors;
mod fusion;
mod int4;
mod ptv3;

use pyo3::prelude::*;

#[pymodule(gil_used = true)]
#[pyo3(name = "_core")]
fn core_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    // `_core.FusionError` is `gondola_rt.errors.FusionError`, the class the bindings raise.
    m.py().import(errors::MODULE)?;
    m.add("FusionError", m.py().get_type::<errors::FusionError>())?;
    fusion::register(m)?;
    ptv3::register(m)?;
    int4::register(m)?;
    Ok(())
}
