//! The library's long jobs (`prepare`, `train`, `experiment`) from Python: each runs on
//! a thread of its own while the calling thread, GIL released between looks, watches
//! for Ctrl-C; on one it asks the job to stop at its next safe point
//! ([`indoor_geonet::stop`]: training writes a checkpoint first) and raises
//! `KeyboardInterrupt` once the job has stopped.

use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;
use indoor_geonet::cli::{Cli, Command};
use indoor_geonet::stop::{clear_stop_request, request_stop};
use indoor_geonet::train::{TrainConfig, TrainInvocation};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use crate::errors::{panic_to_py, to_py};

/// How often the calling thread looks for a pending Ctrl-C while a job runs.
const SIGNAL_POLL: Duration = Duration::from_millis(50);

/// The job thread's stack, bytes: what the command line's main thread has on Linux.
const JOB_STACK_BYTES: usize = 8 << 20;

/// Runs `job` on a thread of its own, interruptible from Python (see the module's doc).
fn run_job<T: Send>(py: Python<'_>, job: impl FnOnce() -> indoor_geonet::Result<T> + Send) -> PyResult<T> {
    clear_stop_request();
    let mut interrupt: Option<PyErr> = None;
    let joined: PyResult<_> = std::thread::scope(|scope| {
        // The job gets the main thread's usual stack (8 MiB), not a spawned thread's 2.
        let handle = std::thread::Builder::new()
            .name("indoor-geonet job".into())
            .stack_size(JOB_STACK_BYTES)
            .spawn_scoped(scope, job)
            .map_err(|e| PyRuntimeError::new_err(format!("could not start the job's thread: {e}")))?;
        while !handle.is_finished() {
            py.detach(|| std::thread::sleep(SIGNAL_POLL));
            if interrupt.is_none()
                && let Err(e) = py.check_signals()
            {
                eprintln!("stopping at the next safe point (the step or snippet in progress finishes first) ...");
                request_stop();
                interrupt = Some(e);
            }
        }
        Ok(handle.join())
    });
    clear_stop_request();
    let result = joined?.map_err(panic_to_py)?;
    match (result, interrupt) {
        // An interrupted job's own message says where it stopped and how to go on.
        (Err(e), _) => Err(to_py(e)),
        // Finished before it reached a safe point: the work is whole, the signal stands.
        (Ok(_), Some(signal)) => Err(signal),
        (Ok(v), None) => Ok(v),
    }
}

/// Parses `argv` (without the program name) as an `indoor-geonet` command line, with
/// clap's message as a `ValueError`.
fn parse(argv: Vec<String>) -> PyResult<Command> {
    let args = std::iter::once("indoor-geonet".to_string()).chain(argv);
    Cli::try_parse_from(args).map(|cli| cli.command).map_err(|e| PyValueError::new_err(e.to_string()))
}

/// `indoor-geonet prepare ARGV...`; returns its summary as JSON (`null` for `--verify`
/// and `--test-files`).
#[pyfunction]
pub fn prepare(py: Python<'_>, argv: Vec<String>) -> PyResult<String> {
    let mut full = vec!["prepare".to_string()];
    full.extend(argv);
    let Command::Prepare(args) = parse(full)? else { unreachable!("parsed as prepare") };
    let summary = run_job(py, move || indoor_geonet::cli::prepare::prepare(&args))?;
    Ok(serde_json::to_string(&summary).expect("serialises"))
}

/// `indoor-geonet train`: the configuration from the TOML file `config_path`, or from
/// `config_json` (a JSON object with the TOML file's layout), or the defaults; then
/// `overrides` (`key=value`, as `--set`). Returns the outcome as JSON: `steps`,
/// `model`, `best` and `last_validation`.
#[pyfunction]
#[pyo3(signature = (config_path, config_json, overrides, resume, progress))]
pub fn train(
    py: Python<'_>,
    config_path: Option<PathBuf>,
    config_json: Option<String>,
    overrides: Vec<String>,
    resume: bool,
    progress: bool,
) -> PyResult<String> {
    let config = match (config_path, config_json) {
        (Some(_), Some(_)) => return Err(PyValueError::new_err("config: give a file or a dict, not both")),
        (path, None) => TrainConfig::load(path.as_deref(), &overrides).map_err(to_py)?,
        (None, Some(json)) => {
            let value: serde_json::Value = serde_json::from_str(&json).map_err(|e| PyValueError::new_err(format!("config: {e}")))?;
            let table: toml::Table =
                toml::Table::try_from(value).map_err(|e| PyValueError::new_err(format!("config: not a TOML table: {e}")))?;
            TrainConfig::from_table(table, &overrides).map_err(to_py)?
        }
    };
    let outcome = run_job(py, move || indoor_geonet::train::train(&config, &TrainInvocation { resume, progress }))?;
    let json = serde_json::json!({
        "steps": outcome.steps,
        "model": outcome.model_path,
        "best": outcome.best_path,
        "last_validation": outcome.last_validation,
    });
    Ok(json.to_string())
}

/// `indoor-geonet experiment ARGV...`; returns the `metrics.json` it wrote, as text.
#[pyfunction]
pub fn experiment(py: Python<'_>, argv: Vec<String>) -> PyResult<String> {
    let mut full = vec!["experiment".to_string()];
    full.extend(argv);
    let Command::Experiment(args) = parse(full)? else { unreachable!("parsed as experiment") };
    let out = args.out.clone();
    run_job(py, move || indoor_geonet::cli::experiment::run(&args))?;
    let path = out.join("metrics.json");
    std::fs::read_to_string(&path).map_err(|e| to_py(indoor_geonet::Error::io(&path, e)))
}
