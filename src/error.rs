//! The one error type of the library: every fallible call returns [`Result`]. Each variant
//! names what failed: wgpu's own errors (caught by error scopes) are `Validation`,
//! `OutOfMemory` and `DeviceLost`; tgraph's own checks have variants of their own (`Shape`,
//! `Layout`, `KernelLimit`, `TooLarge`, `NonFinite`, `Anomaly`, …), and `InvalidInput` is a
//! bad configuration or input value.
use std::fmt;
use std::path::PathBuf;

/// The library's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can fail in tgraph, by what failed.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    // ---- device -------------------------------------------------------------------------
    /// No adapter at all: no GPU and no software driver.
    #[error("no GPU adapter found. {hint}")]
    NoAdapter {
        /// How to install one (Mesa's lavapipe on a machine without a GPU).
        hint: String,
    },
    /// No adapter's name contains the requested one (`WGPU_ADAPTER_NAME`).
    #[error("no adapter matches {requested:?}; available: {}", available.join(", "))]
    AdapterNotFound {
        /// The name asked for.
        requested: String,
        /// The adapters there are.
        available: Vec<String>,
    },
    /// The adapter refused a device (limits or features it lacks).
    #[error("could not create a device on {adapter}: {msg}")]
    RequestDevice {
        /// The adapter's name.
        adapter: String,
        /// wgpu's reason.
        msg: String,
    },
    /// An error wgpu reported (its validation error scope, or an uncaptured error of earlier
    /// work); never one of tgraph's own checks.
    #[error("wgpu validation error in {op}: {msg}")]
    Validation {
        /// The work that was being recorded or submitted.
        op: String,
        /// wgpu's message.
        msg: String,
    },
    /// The device ran out of memory (wgpu's out-of-memory error scope).
    #[error("out of GPU memory in {op}: {msg}")]
    OutOfMemory {
        /// The work that was being recorded or submitted.
        op: String,
        /// wgpu's message.
        msg: String,
    },
    /// The device is gone; an [`Engine`](crate::Engine) on it cannot be used again.
    #[error("device lost ({msg}); create a new Engine")]
    DeviceLost {
        /// wgpu's reason.
        msg: String,
    },
    /// Mapping a readback buffer failed.
    #[error("GPU readback failed: {0}")]
    Readback(String),
    /// A kernel needs more of a device limit than the device allows.
    #[error("kernel {kernel} needs {limit} = {needs} but the device on {adapter} allows {allowed}")]
    KernelLimit {
        /// The kernel (`family::entry`).
        kernel: String,
        /// The wgpu limit's name.
        limit: String,
        /// What the kernel needs of it.
        needs: u64,
        /// What the device allows.
        allowed: u64,
        /// The adapter's name.
        adapter: String,
    },
    /// A buffer larger than one binding may be, or a size past the kernels' u32 indices.
    #[error("{what} needs {bytes} bytes in one binding but the adapter allows {limit}")]
    TooLarge {
        /// What is too large.
        what: String,
        /// Its size.
        bytes: u64,
        /// The limit it exceeds.
        limit: u64,
    },
    /// A kernel module that naga cannot reflect, or an entry point it does not have.
    #[error("shader module {module}: {msg}")]
    Shader {
        /// The kernel family.
        module: String,
        /// What is wrong.
        msg: String,
    },
    /// A lock of the engine was poisoned by a panic on another thread.
    #[error("{0}: poisoned by a panic on another thread")]
    Poisoned(String),

    // ---- input --------------------------------------------------------------------------
    /// A configuration or input value out of range (n < 2, a zero width, an unknown name…).
    #[error("invalid input: {0}")]
    InvalidInput(String),
    /// An input of the wrong shape or length.
    #[error("shape mismatch for {what}: expected {expected}, got {got}")]
    Shape {
        /// The input.
        what: String,
        /// The shape it must have.
        expected: String,
        /// The shape it has.
        got: String,
    },
    /// Buffers or views that do not fit what a kernel reads and writes: a binding shorter
    /// than the dispatch's reach, a binding count or params struct other than its family's,
    /// a fused epilogue's operands laid out unlike its output.
    #[error("{op}: bad layout: {msg}")]
    Layout {
        /// The op or kernel.
        op: String,
        /// What does not fit.
        msg: String,
    },
    /// A NaN or infinity in an input.
    #[error("{what}: non-finite value {value} at index {index}")]
    NonFinite {
        /// The input.
        what: String,
        /// The first bad element.
        index: usize,
        /// Its value.
        value: f64,
    },
    /// Non-finite values that a step produced, traced to the first op that made them.
    #[error("non-finite values first produced by {op} (output {tensor}) during {phase}")]
    Anomaly {
        /// The op.
        op: String,
        /// Its output (or gradient) that holds them.
        tensor: String,
        /// Forward or backward.
        phase: Phase,
    },

    // ---- files --------------------------------------------------------------------------
    // The cause is in the message and deliberately not a `source()` (thiserror would make a
    // field named `source` one), so `{:#}` does not print it twice.
    /// Reading or writing a file failed.
    #[error("{}: {cause}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating system's error.
        cause: std::io::Error,
    },
    /// A safetensors file that cannot be read (or written).
    #[error("{}: {msg}", path.display())]
    Safetensors {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// A checkpoint that does not fit the head (names, shapes, format).
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// A text file (a rig, a pose list) with a bad line.
    #[error("{}:{line}: {msg}", path.display())]
    Parse {
        /// The file.
        path: PathBuf,
        /// The line, from 1.
        line: usize,
        /// What is wrong.
        msg: String,
    },
    /// A safetensors metadata entry that is missing or malformed.
    #[error("metadata key {key:?}: {msg}")]
    Metadata {
        /// The key.
        key: String,
        /// What is wrong.
        msg: String,
    },

    // ---- geometry -----------------------------------------------------------------------
    /// Poses or cameras that geometry cannot work with.
    #[error("geometry: {0}")]
    Geometry(String),
    /// A rotation that is not orthonormal within the tolerance.
    #[error("rotation of camera {index} is not orthonormal (|RᵀR − I| = {deviation:.2e}, tolerance {tolerance:.0e})")]
    NotOrthonormal {
        /// The camera.
        index: usize,
        /// `|RᵀR − I|`.
        deviation: f64,
        /// The tolerance.
        tolerance: f64,
    },
    /// A sequence whose cameras all coincide: its targets cannot be normalised.
    #[error("sequence {sequence}: all cameras coincide (max target norm {max_norm:.3e} < 1e-12); targets cannot be normalised")]
    CoincidentCameras {
        /// The sequence.
        sequence: usize,
        /// The largest target norm.
        max_norm: f64,
    },
}

/// Where in a training step something happened.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Recording or running the forward pass.
    Forward,
    /// Running the backward pass.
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
    /// An I/O error on `path`.
    pub fn io(path: impl Into<PathBuf>, cause: std::io::Error) -> Self {
        Error::Io { path: path.into(), cause }
    }
    /// A shape mismatch: `what` should be `expected` and is `got`.
    pub fn shape(what: impl Into<String>, expected: impl ToString, got: impl ToString) -> Self {
        Error::Shape { what: what.into(), expected: expected.to_string(), got: got.to_string() }
    }
}
