//! PyO3 bindings (`gondola_rt._core`), one module per domain: `fusion`, `ptv3`, `int4`; the
//! argument conversions they share are in `convert`. Arguments are checked with errors that name
//! them, the GIL is released around the work, and outputs move into numpy arrays without copying.

mod convert;
mod fusion;
mod int4;
mod ptv3;

use pyo3::create_exception;
use pyo3::exceptions::{PyException, PyValueError};
use pyo3::prelude::*;

use crate::error::CoreError;

create_exception!(
    _core,
    FusionError,
    PyException,
    "Internal failure of the fusion core (not bad input)."
);

impl From<CoreError> for PyErr {
    fn from(e: CoreError) -> PyErr {
        match e {
            CoreError::Input { .. } => PyValueError::new_err(e.to_string()),
            CoreError::Internal(_) => FusionError::new_err(e.to_string()),
        }
    }
}

#[pymodule(gil_used = true)]
#[pyo3(name = "_core")]
fn core_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add("FusionError", m.py().get_type::<FusionError>())?;
    fusion::register(m)?;
    ptv3::register(m)?;
    int4::register(m)?;
    Ok(())
}
