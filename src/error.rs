//! The one error type of the library: every fallible call returns [`Result`]. Each variant
//! names what failed: wgpu's own errors (caught by error scopes) are `Validation`,
//! `OutOfMemory` and `DeviceLost`; tgraph's own checks have variants of their own (`Shape`,
//! `Layout`, `KernelLimit`, `TooLarge`, `NonFinite`, `Anomaly`, …), and `InvalidInput` is a
//! bad configuration or input value.
use std::fmt;
use std::path::PathBuf;

pub type Result<T, E = Error> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    // ---- device -------------------------------------------------------------------------
    #[error("no GPU adapter found. {hint}")]
    NoAdapter { hint: String },
    #[error("no adapter matches {requested:?}; available: {}", available.join(", "))]
    AdapterNotFound { requested: String, available: Vec<String> },
    #[error("could not create a device on {adapter}: {msg}")]
    RequestDevice { adapter: String, msg: String },
    /// An error wgpu reported (its validation error scope, or an uncaptured error of earlier
    /// work); never one of tgraph's own checks.
    #[error("wgpu validation error in {op}: {msg}")]
    Validation { op: String, msg: String },
    #[error("out of GPU memory in {op}: {msg}")]
    OutOfMemory { op: String, msg: String },
    #[error("device lost ({msg}); create a new Engine")]
    DeviceLost { msg: String },
    #[error("GPU readback failed: {0}")]
    Readback(String),
    #[error("kernel {kernel} needs {limit} = {needs} but the device on {adapter} allows {allowed}")]
    KernelLimit { kernel: String, limit: String, needs: u64, allowed: u64, adapter: String },
    #[error("{what} needs {bytes} bytes in one binding but the adapter allows {limit}")]
    TooLarge { what: String, bytes: u64, limit: u64 },
    /// A kernel module that naga cannot reflect, or an entry point it does not have.
    #[error("shader module {module}: {msg}")]
    Shader { module: String, msg: String },
    /// A lock of the engine was poisoned by a panic on another thread.
    #[error("{0}: poisoned by a panic on another thread")]
    Poisoned(String),

    // ---- input --------------------------------------------------------------------------
    #[error("invalid input: {0}")]
    InvalidInput(String),
    #[error("shape mismatch for {what}: expected {expected}, got {got}")]
    Shape { what: String, expected: String, got: String },
    /// Buffers or views that do not fit what a kernel reads and writes: a binding shorter
    /// than the dispatch's reach, a binding count or params struct other than its family's,
    /// a fused epilogue's operands laid out unlike its output.
    #[error("{op}: bad layout: {msg}")]
    Layout { op: String, msg: String },
    #[error("{what}: non-finite value {value} at index {index}")]
    NonFinite { what: String, index: usize, value: f64 },
    #[error("non-finite values first produced by {op} (output {tensor}) during {phase}")]
    Anomaly { op: String, tensor: String, phase: Phase },

    // ---- files --------------------------------------------------------------------------
    // The cause is in the message and deliberately not a `source()` (thiserror would make a
    // field named `source` one), so `{:#}` does not print it twice.
    #[error("{}: {cause}", path.display())]
    Io { path: PathBuf, cause: std::io::Error },
    #[error("{}: {msg}", path.display())]
    Safetensors { path: PathBuf, msg: String },
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("{}:{line}: {msg}", path.display())]
    Parse { path: PathBuf, line: usize, msg: String },
    #[error("metadata key {key:?}: {msg}")]
    Metadata { key: String, msg: String },

    // ---- geometry -----------------------------------------------------------------------
    #[error("geometry: {0}")]
    Geometry(String),
    #[error("rotation of camera {index} is not orthonormal (|RᵀR − I| = {deviation:.2e}, tolerance {tolerance:.0e})")]
    NotOrthonormal { index: usize, deviation: f64, tolerance: f64 },
    #[error("sequence {sequence}: all cameras coincide (max target norm {max_norm:.3e} < 1e-12); targets cannot be normalised")]
    CoincidentCameras { sequence: usize, max_norm: f64 },
}

/// Where in a training step something happened.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    Forward,
    Backward,
}

impl fmt::Display for Phase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Phase::Forward => "forward",
            Phase::Backward => "backward",
        })
    }
}

impl Error {
    pub fn io(path: impl Into<PathBuf>, cause: std::io::Error) -> Self {
        Error::Io { path: path.into(), cause }
    }
    pub fn shape(what: impl Into<String>, expected: impl ToString, got: impl ToString) -> Self {
        Error::Shape { what: what.into(), expected: expected.to_string(), got: got.to_string() }
    }
}
