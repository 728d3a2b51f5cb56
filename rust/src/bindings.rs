//! The Python binding: translates types, releases the GIL, maps errors. No model code.

use crate::batch;
use crate::control::{design_speed_pi as so_design, SoDesign};
use crate::effects::DATA_DRIVEN_FEATURES;
use crate::error::CoreError;
use crate::model::{self, Fidelity, RunInputs, SimOutput, OUTPUT_NAMES, SUMMARY_NAMES};
use crate::params::{Params, PARAM_NAMES};
use numpy::{IntoPyArray, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use std::collections::BTreeMap;

create_exception!(
    _core,
    CoreException,
    PyException,
    "Base class of the core's errors."
);
create_exception!(
    _core,
    InvalidParameterError,
    CoreException,
    "A parameter is out of range, unknown or missing."
);
create_exception!(
    _core,
    InvalidTableError,
    CoreException,
    "A table input (cam, polynomial) is malformed."
);
create_exception!(
    _core,
    DivergedError,
    CoreException,
    "The simulation diverged (NaN, inf or runaway)."
);

fn to_py(e: CoreError) -> PyErr {
    Python::with_gil(|py| {
        let (err, attrs): (PyErr, Vec<(&str, PyObject)>) = match &e {
            CoreError::InvalidParameter { name, value, .. } => (
                InvalidParameterError::new_err(e.to_string()),
                vec![
                    ("name", name.into_pyobject(py).unwrap().into_any().unbind()),
                    (
                        "value",
                        value.into_pyobject(py).unwrap().into_any().unbind(),
                    ),
                ],
            ),
            CoreError::UnknownParameter { name } | CoreError::MissingParameter { name } => (
                InvalidParameterError::new_err(e.to_string()),
                vec![("name", name.into_pyobject(py).unwrap().into_any().unbind())],
            ),
            CoreError::InvalidTable { name, .. } => (
                InvalidTableError::new_err(e.to_string()),
                vec![("name", name.into_pyobject(py).unwrap().into_any().unbind())],
            ),
            CoreError::Diverged { t, signal, value } => (
                DivergedError::new_err(e.to_string()),
                vec![
                    ("t", t.into_pyobject(py).unwrap().into_any().unbind()),
                    (
                        "signal",
                        signal.into_pyobject(py).unwrap().into_any().unbind(),
                    ),
                    (
                        "value",
                        value.into_pyobject(py).unwrap().into_any().unbind(),
                    ),
                ],
            ),
        };
        let v = err.value(py);
        for (k, o) in attrs {
            let _ = v.setattr(k, o);
        }
        err
    })
}

/// One run's inputs as Python hands them over.
#[derive(FromPyObject)]
#[pyo3(from_item_all)]
struct PyRun<'py> {
    params: BTreeMap<String, f64>,
    cam_angle: PyReadonlyArray1<'py, f64>,
    cam_height: PyReadonlyArray1<'py, f64>,
    poly: PyReadonlyArray1<'py, f64>,
    dd_coeffs: PyReadonlyArray1<'py, f64>,
}

fn to_inputs(r: &PyRun<'_>) -> PyResult<RunInputs> {
    let params =
        Params::from_pairs(r.params.iter().map(|(k, v)| (k.as_str(), *v))).map_err(to_py)?;
    let vec = |a: &PyReadonlyArray1<'_, f64>| -> PyResult<Vec<f64>> { Ok(a.as_array().to_vec()) };
    Ok(RunInputs {
        params,
        cam_angle: vec(&r.cam_angle)?,
        cam_height: vec(&r.cam_height)?,
        poly: vec(&r.poly)?,
        dd_coeffs: vec(&r.dd_coeffs)?,
    })
}

fn result_to_py<'py>(
    py: Python<'py>,
    out: SimOutput,
    with_outputs: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    let summary = PyDict::new(py);
    for (k, v) in out.summary.pairs() {
        summary.set_item(k, v)?;
    }
    d.set_item("summary", summary)?;
    if with_outputs {
        let arr = numpy::ndarray::Array2::from_shape_vec((out.n_rows, out.n_cols), out.data)
            .map_err(|e| InvalidTableError::new_err(e.to_string()))?;
        let a: Bound<'py, PyArray2<f64>> = arr.into_pyarray(py);
        d.set_item("data", a)?;
    }
    Ok(d)
}

/// simulate(run: dict, fidelity: str, outputs: bool = True) -> dict
#[pyfunction]
#[pyo3(signature = (run, fidelity = "averaged", outputs = true))]
fn simulate<'py>(
    py: Python<'py>,
    run: PyRun<'py>,
    fidelity: &str,
    outputs: bool,
) -> PyResult<Bound<'py, PyDict>> {
    let fid = Fidelity::parse(fidelity).map_err(to_py)?;
    let inputs = to_inputs(&run)?;
    let out = no_panic(py, || model::simulate(&inputs, fid))?.map_err(to_py)?;
    result_to_py(py, out, outputs)
}

/// simulate_batch(runs: list[dict], fidelity, threads=None, outputs=True) -> list[dict | Exception]
///
/// A run that fails gives its exception object in place of a result, so one bad recipe
/// does not lose the others.
/// Runs `f` with the GIL released; a panic in the core (a bug: the core returns errors
/// for everything a caller can cause) becomes a `CoreException`, never a crash of the
/// interpreter or a `PanicException`.
fn no_panic<T: Send>(py: Python<'_>, f: impl FnOnce() -> T + Send) -> PyResult<T> {
    py.allow_threads(|| std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)))
        .map_err(|p| {
            let what = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            CoreException::new_err(format!("internal error in the core: {what}"))
        })
}

#[pyfunction]
#[pyo3(signature = (runs, fidelity = "averaged", threads = None, outputs = true, lanes = None))]
fn simulate_batch<'py>(
    py: Python<'py>,
    runs: Vec<PyRun<'py>>,
    fidelity: &str,
    threads: Option<usize>,
    outputs: bool,
    lanes: Option<usize>,
) -> PyResult<Bound<'py, PyList>> {
    let fid = Fidelity::parse(fidelity).map_err(to_py)?;
    batch::check_lanes(lanes).map_err(to_py)?;
    let inputs = runs.iter().map(to_inputs).collect::<PyResult<Vec<_>>>()?;
    let results = no_panic(py, || {
        batch::simulate_batch_lanes(&inputs, fid, threads, lanes)
    })?
    .map_err(to_py)?;
    let list = PyList::empty(py);
    for r in results {
        match r {
            Ok(out) => list.append(result_to_py(py, out, outputs)?)?,
            Err(e) => list.append(to_py(e).value(py))?,
        }
    }
    Ok(list)
}

/// simulate_overrides(base: dict, names: list[str], values: (n, k) array, fidelity,
/// threads=None) -> (summaries: (n, len(SUMMARY_NAMES)) array, errors: list[Exception | None])
///
/// Run i is `base` with its parameters `names[j]` set to `values[i, j]`; summaries only
/// (columns `SUMMARY_NAMES`, a row of NaN where the run failed, its exception in
/// `errors`). The GIL is released while the runs go on all cores.
#[pyfunction]
#[pyo3(signature = (base, names, values, fidelity = "averaged", threads = None, lanes = None))]
#[allow(clippy::too_many_arguments)] // the Python signature
fn simulate_overrides<'py>(
    py: Python<'py>,
    base: PyRun<'py>,
    names: Vec<String>,
    values: PyReadonlyArray2<'py, f64>,
    fidelity: &str,
    threads: Option<usize>,
    lanes: Option<usize>,
) -> PyResult<(Bound<'py, PyArray2<f64>>, Bound<'py, PyList>)> {
    let fid = Fidelity::parse(fidelity).map_err(to_py)?;
    batch::check_lanes(lanes).map_err(to_py)?;
    let inputs = to_inputs(&base)?;
    let v = values.as_array();
    let (n, k) = (v.nrows(), v.ncols());
    if k != names.len() {
        return Err(to_py(CoreError::InvalidTable {
            name: "values".into(),
            reason: format!("{k} columns for {} names", names.len()),
        }));
    }
    // Row-major whatever the array's layout.
    let flat: Vec<f64> = v.iter().copied().collect();
    let names: Vec<&str> = names.iter().map(String::as_str).collect();
    let results = no_panic(py, || {
        batch::simulate_overrides_lanes(&inputs, &names, &flat, n, fid, threads, lanes)
    })?
    .map_err(to_py)?;
    let m = SUMMARY_NAMES.len();
    let mut out = numpy::ndarray::Array2::<f64>::from_elem((n, m), f64::NAN);
    let errors = PyList::empty(py);
    for (i, r) in results.into_iter().enumerate() {
        match r {
            Ok(s) => {
                for (j, (_, x)) in s.pairs().into_iter().enumerate() {
                    out[(i, j)] = x;
                }
                errors.append(py.None())?;
            }
            Err(e) => errors.append(to_py(e).value(py))?,
        }
    }
    Ok((out.into_pyarray(py), errors))
}

/// design_speed_pi(k_t, inertia, pole_pairs, t_i, t_omega, k_i=1.0) -> (kp, ki)
#[pyfunction]
#[pyo3(signature = (k_t, inertia, pole_pairs, t_i, t_omega, k_i = 1.0))]
fn design_speed_pi(
    k_t: f64,
    inertia: f64,
    pole_pairs: f64,
    t_i: f64,
    t_omega: f64,
    k_i: f64,
) -> PyResult<(f64, f64)> {
    for (n, v) in [
        ("k_t", k_t),
        ("inertia", inertia),
        ("pole_pairs", pole_pairs),
        ("k_i", k_i),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(to_py(CoreError::invalid(n, v, "must be finite and > 0")));
        }
    }
    if !(t_i.is_finite()
        && t_omega.is_finite()
        && t_i >= 0.0
        && t_omega >= 0.0
        && t_i + t_omega > 0.0)
    {
        return Err(to_py(CoreError::invalid(
            "t_i",
            t_i,
            "t_i, t_omega must be >= 0 with a positive sum",
        )));
    }
    Ok(so_design(&SoDesign {
        k_t,
        inertia,
        pole_pairs,
        k_i,
        t_i,
        t_omega,
    }))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add_function(wrap_pyfunction!(simulate, m)?)?;
    m.add_function(wrap_pyfunction!(simulate_batch, m)?)?;
    m.add_function(wrap_pyfunction!(simulate_overrides, m)?)?;
    m.add_function(wrap_pyfunction!(design_speed_pi, m)?)?;
    m.add("OUTPUT_NAMES", OUTPUT_NAMES.to_vec())?;
    m.add("PARAM_NAMES", PARAM_NAMES.to_vec())?;
    m.add("SUMMARY_NAMES", SUMMARY_NAMES.to_vec())?;
    m.add("DATA_DRIVEN_FEATURES", DATA_DRIVEN_FEATURES.to_vec())?;
    m.add("LANES", model::LANES)?;
    m.add("LANE_ISA", model::lane_isa())?;
    m.add("CoreException", py.get_type::<CoreException>())?;
    m.add(
        "InvalidParameterError",
        py.get_type::<InvalidParameterError>(),
    )?;
    m.add("InvalidTableError", py.get_type::<InvalidTableError>())?;
    m.add("DivergedError", py.get_type::<DivergedError>())?;
    Ok(())
}
