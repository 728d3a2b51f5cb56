//! capper-tune core: a digital twin of a dual-axis servo capping machine.
//!
//! The modules below never touch Python; `bindings` (feature `python`) is the only layer
//! that does.

// The unit tests that share the integration tests' fixtures (`tests/common`) name the
// crate as those do.
#[cfg(test)]
extern crate self as capper_core;

pub mod batch;
pub mod control;
pub mod effects;
pub mod error;
pub mod model;
pub mod params;
pub mod pmsm;
pub mod tables;
pub mod transforms;

#[cfg(feature = "python")]
mod bindings;

#[cfg(feature = "python")]
#[pyo3::pymodule]
fn _core(m: &pyo3::Bound<'_, pyo3::types::PyModule>) -> pyo3::PyResult<()> {
    bindings::register(m)
}
