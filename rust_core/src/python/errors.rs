//! The Python classes the bindings raise: those of `gondola_rt.errors` (imported once, at module
//! init, so a missing module fails the import of `_core` instead of a later raise), one per
//! domain error enum. Only TypeErrors for arguments of the wrong Python type stay builtin.

use pyo3::prelude::*;

use crate::fusion::FusionError as CoreFusionError;
use crate::ptv3::Ptv3Error;

pyo3::import_exception!(gondola_rt.errors, FusionError);
pyo3::import_exception!(gondola_rt.errors, PolicyError);

/// The module that defines the classes; `_core`'s init imports it first.
pub(super) const MODULE: &str = "gondola_rt.errors";

impl From<CoreFusionError> for PyErr {
    fn from(e: CoreFusionError) -> PyErr {
        FusionError::new_err(e.to_string())
    }
}

impl From<Ptv3Error> for PyErr {
    fn from(e: Ptv3Error) -> PyErr {
        PolicyError::new_err(e.to_string())
    }
}

/// Which domain an argument belongs to, so a bad value raises that domain's class.
#[derive(Debug, Clone, Copy)]
pub(super) enum Domain {
    Fusion,
    Policy,
}

impl Domain {
    /// The domain's ValueError subclass with `msg`.
    pub(super) fn value_error(self, msg: impl Into<String>) -> PyErr {
        let msg = msg.into();
        match self {
            Domain::Fusion => FusionError::new_err(msg),
            Domain::Policy => PolicyError::new_err(msg),
        }
    }
}
