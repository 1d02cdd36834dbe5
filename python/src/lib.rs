//! `medial_stream._native`: the Rust side of the Python package — run a job in this process
//! and check one. Everything that reads a finished run is pure Python over the run's files
//! (`medial_stream/__init__.py`): they are NumPy `.npy` and binary PLY, memory-mapped there
//! without copying.

use std::path::PathBuf;

use medial_stream::config::JobConfig;
use medial_stream::pipeline::{job, RunOptions};
use pyo3::create_exception;
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

create_exception!(
    _native,
    MedialStreamError,
    PyRuntimeError,
    "A job failed: bad input, a damaged run directory, a budget it cannot fit, ..."
);
create_exception!(
    _native,
    ConfigError,
    PyValueError,
    "A job's configuration is wrong: an unknown key or a value out of range."
);

/// The library's one-line error as the Python exception of its kind.
fn to_py(e: medial_stream::Error) -> PyErr {
    match e {
        medial_stream::Error::Config { .. } => ConfigError::new_err(e.to_string()),
        other => MedialStreamError::new_err(other.to_string()),
    }
}

fn load(
    config: Option<PathBuf>,
    overrides: Vec<String>,
) -> PyResult<(JobConfig, medial_stream::config::Source)> {
    JobConfig::load(config.as_deref(), &overrides).map_err(to_py)
}

/// Run a job: the job file `config` (or none), then each `section.key=value` of
/// `overrides` as `--set` would. Returns the run directory. The GIL is released while the
/// stages run; `force` starts over in a run directory made by another job.
#[pyfunction]
#[pyo3(signature = (config=None, overrides=Vec::new(), force=false))]
fn run(
    py: Python<'_>,
    config: Option<PathBuf>,
    overrides: Vec<String>,
    force: bool,
) -> PyResult<PathBuf> {
    let (cfg, source) = load(config, overrides)?;
    let opts = RunOptions { force, quiet: true };
    let summary = py
        .detach(|| job::run(&cfg, &source, &opts))
        .map_err(to_py)?;
    Ok(std::path::absolute(&summary.run_dir).unwrap_or(summary.run_dir))
}

/// The job with every default filled in, as JSON text (what `medial-stream check --json`
/// prints), or the reason it is not valid.
#[pyfunction]
#[pyo3(signature = (config=None, overrides=Vec::new()))]
fn check(config: Option<PathBuf>, overrides: Vec<String>) -> PyResult<String> {
    let (cfg, _) = load(config, overrides)?;
    cfg.validate().map_err(to_py)?;
    serde_json::to_string(&cfg).map_err(|e| PyRuntimeError::new_err(e.to_string()))
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(run, m)?)?;
    m.add_function(wrap_pyfunction!(check, m)?)?;
    m.add("MedialStreamError", m.py().get_type::<MedialStreamError>())?;
    m.add("ConfigError", m.py().get_type::<ConfigError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
