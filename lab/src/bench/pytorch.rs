//! The PyTorch baseline: the step server (`benches/pytorch_step.py --serve`) as a
//! subprocess, where it runs, and its answers.
use super::BenchError;
use tgraph::Repr;
use tgraph::Result;

/// Where the PyTorch baseline runs (`benches/pytorch_step.py --device`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum TorchDevice {
    /// 2 threads, fp32, a 2048³ sgemm peak: the baseline as it always was.
    #[default]
    Cpu,
    /// fp32 with TF32 off, plus TF32 and bf16-autocast rows; fused AdamW; CUDA events.
    Cuda,
    /// Apple's Metal backend: fp32, fused AdamW.
    Mps,
}

impl TorchDevice {
    pub const ALL: [TorchDevice; 3] = [TorchDevice::Cpu, TorchDevice::Cuda, TorchDevice::Mps];

    pub fn as_str(self) -> &'static str {
        match self {
            TorchDevice::Cpu => "cpu",
            TorchDevice::Cuda => "cuda",
            TorchDevice::Mps => "mps",
        }
    }

    pub fn parse(s: &str) -> Option<TorchDevice> {
        Self::ALL.into_iter().find(|d| d.as_str() == s)
    }
}

/// A PyTorch step server (`benches/pytorch_step.py --serve`): one request, one answer.
pub struct PyTorch {
    child: std::process::Child,
    out: std::io::BufReader<std::process::ChildStdout>,
    /// The precisions the server times on its device (`fp32` first).
    pub precisions: Vec<String>,
    pub device: TorchDevice,
}

/// One answer of the server: the wall-clock figure and the device-event one.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Timed {
    pub wall: f64,
    pub event: f64,
}

/// Where the step script is: `TGRAPH_PYTORCH_SCRIPT`, else the source tree's.
fn pytorch_script() -> std::path::PathBuf {
    std::env::var_os("TGRAPH_PYTORCH_SCRIPT").map(Into::into).unwrap_or_else(|| {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../benches/pytorch_step.py")
    })
}

/// Whether `python`'s PyTorch can run on `device` (`pytorch_step.py --check-device`): `Err`
/// is the script's one-line reason, e.g. no CUDA in that build or no GPU visible.
pub fn check_pytorch_device(
    python: &std::path::Path,
    device: TorchDevice,
) -> std::result::Result<(), String> {
    let script = pytorch_script();
    let out = std::process::Command::new(python)
        .arg(&script)
        .args(["--check-device", "--device", device.as_str()])
        .stderr(std::process::Stdio::inherit())
        .output()
        .map_err(|e| format!("starting {} {}: {e}", python.display(), script.display()))?;
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text.lines().last().unwrap_or("").trim();
    if out.status.success() && line == format!("ok {}", device.as_str()) {
        return Ok(());
    }
    let reason = strip_error(line, device);
    Err(if reason.is_empty() {
        format!("{} {} --check-device failed", python.display(), script.display())
    } else {
        reason.to_string()
    })
}

/// The reason in the script's `error: [--device DEV: ]REASON` line.
fn strip_error(line: &str, device: TorchDevice) -> &str {
    let line = line.strip_prefix("error: ").unwrap_or(line);
    line.strip_prefix(&format!("--device {}: ", device.as_str())).unwrap_or(line)
}

/// Parses `WALL EVENT` (or a lone `WALL`, whose event figure is then the same).
fn parse_timed(line: &str) -> Option<Timed> {
    let mut words = line.split_whitespace().map(|w| w.parse::<f64>().ok());
    let wall = words.next()??;
    let event = match words.next() {
        Some(e) => e?,
        None => wall,
    };
    (words.next().is_none() && wall.is_finite() && event.is_finite()).then_some(Timed { wall, event })
}

impl PyTorch {
    /// Starts the server on `device` and waits for it to be ready.
    pub fn start(python: &std::path::Path, device: TorchDevice) -> std::result::Result<PyTorch, String> {
        use std::io::BufRead;
        use std::process::{Command, Stdio};
        let script = pytorch_script();
        let mut child = Command::new(python)
            .arg(&script)
            .args(["--serve", "--threads", "2", "--device", device.as_str()])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .map_err(|e| format!("starting {} {}: {e}", python.display(), script.display()))?;
        let out =
            std::io::BufReader::new(child.stdout.take().ok_or("no stdout from the PyTorch step server")?);
        let mut py = PyTorch { child, out, precisions: Vec::new(), device };
        let mut line = String::new();
        py.out.read_line(&mut line).map_err(|e| e.to_string())?;
        let mut words = line.split_whitespace();
        if words.next() != Some("ready") {
            let line = line.trim();
            return Err(if line.starts_with("error: ") {
                strip_error(line, device).to_string()
            } else {
                format!("the PyTorch step server did not start ({line:?})")
            });
        }
        py.precisions = words.map(String::from).collect();
        if py.precisions.is_empty() {
            // A server from before the precisions were announced: fp32 only.
            py.precisions.push("fp32".into());
        }
        Ok(py)
    }

    fn ask(&mut self, request: &str) -> Result<Timed, BenchError> {
        use std::io::{BufRead, Write};
        let fail = |msg: String| BenchError::PyTorch(format!("step server: {msg}"));
        let stdin = self.child.stdin.as_mut().ok_or_else(|| fail("closed".into()))?;
        writeln!(stdin, "{request}").and_then(|_| stdin.flush()).map_err(|e| fail(e.to_string()))?;
        let mut line = String::new();
        self.out.read_line(&mut line).map_err(|e| fail(e.to_string()))?;
        parse_timed(&line).ok_or_else(|| fail(format!("{request:?} answered {:?}", line.trim())))
    }

    /// Milliseconds of one step of the configuration in `precision` (built and warmed up on
    /// first use): wall clock and device events.
    pub fn step(
        &mut self,
        repr: Repr,
        b: usize,
        n: usize,
        factorized: bool,
        precision: &str,
    ) -> Result<Timed, BenchError> {
        let path = if factorized { "factorised" } else { "naive" };
        self.ask(&format!("step {} {b} {n} {path} {precision}", repr.as_str()))
    }

    /// GFLOP/s of one sgemm in `precision` (2048³ on the CPU, 4096³ on a GPU).
    pub fn peak(&mut self, precision: &str) -> Result<Timed, BenchError> {
        self.ask(&format!("peak {precision}"))
    }

    /// GB/s (read + written) of one large copy on PyTorch's device.
    pub fn copy(&mut self) -> Result<Timed, BenchError> {
        self.ask("copy")
    }
}

impl Drop for PyTorch {
    fn drop(&mut self) {
        // End of input ends the server.
        drop(self.child.stdin.take());
        let _ = self.child.wait();
    }
}

/// A Python with torch: `TGRAPH_PYTHON`, else `python3`; `Err` says what was tried.
pub fn find_pytorch() -> std::result::Result<std::path::PathBuf, String> {
    let candidates: Vec<std::path::PathBuf> =
        std::env::var_os("TGRAPH_PYTHON").map(Into::into).into_iter().chain(["python3".into()]).collect();
    for py in &candidates {
        let ok = std::process::Command::new(py)
            .args(["-c", "import torch"])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if ok {
            return Ok(py.clone());
        }
    }
    let tried: Vec<String> = candidates.iter().map(|p| p.display().to_string()).collect();
    Err(format!("no Python with torch found (tried {}; set TGRAPH_PYTHON)", tried.join(", ")))
}

/// `torch.__version__` of `python`, for the run's metadata; `None` where it does not answer.
pub fn torch_version(python: &std::path::Path) -> Option<String> {
    let out = std::process::Command::new(python)
        .args(["-c", "import torch; print(torch.__version__)"])
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    let text = String::from_utf8_lossy(&out.stdout);
    let version = text.lines().last().unwrap_or("").trim();
    (out.status.success() && !version.is_empty()).then(|| version.to_string())
}
