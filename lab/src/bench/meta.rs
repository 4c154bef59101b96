//! The run's metadata in every bench JSON (`"meta"` of each adapter's entry): which build ran,
//! when, on which adapter and driver, through which dense-layer path, beside which PyTorch.
use super::kernels::linear_path_name;
use tgraph::gpu::Engine;

/// One adapter run's metadata. Every field has a default, so that files written elsewhere (a
/// browser page writes the same schema) load with whatever they know.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct RunMeta {
    /// The commit the binary was built from (`git rev-parse --short HEAD` at build time;
    /// `unknown` for a build outside a git checkout).
    pub commit: String,
    /// When the adapter's run started, UTC, ISO 8601 (`2025-01-31T12:00:00Z`).
    pub date: String,
    /// The WebGPU implementation: `wgpu 30.0.2` here, e.g. `Dawn (Chrome 156)` in a browser.
    pub implementation: String,
    /// The adapter's driver and its version text.
    pub driver: String,
    /// The adapter's name.
    pub adapter: String,
    /// Its backend (Vulkan, Metal, Dx12, Gl).
    pub backend: String,
    /// The dense-layer path the engine ran: `portable`, `cpu` or `cpu-nosg`.
    pub kernel_path: String,
    /// torch's version where the PyTorch baseline ran, else null.
    pub torch: Option<String>,
}

impl RunMeta {
    /// The metadata of a run on `engine`, starting now, beside PyTorch `torch` (its version).
    pub fn of(engine: &Engine, torch: Option<String>) -> RunMeta {
        let a = engine.adapter();
        RunMeta {
            commit: build_commit().to_string(),
            date: utc_now(),
            implementation: implementation(),
            driver: format!("{} {}", a.driver, a.driver_info).trim().to_string(),
            adapter: a.name.clone(),
            backend: a.backend.clone(),
            kernel_path: linear_path_name(engine.linear_path()).to_string(),
            torch,
        }
    }
}

/// The commit this binary was built from (see lab/build.rs), or `unknown`.
pub fn build_commit() -> &'static str {
    env!("TGRAPH_COMMIT")
}

/// `wgpu X.Y.Z`, the version locked at build time (`wgpu 30` where no Cargo.lock was found).
pub fn implementation() -> String {
    match env!("TGRAPH_WGPU_VERSION") {
        "" => "wgpu 30".to_string(),
        v => format!("wgpu {v}"),
    }
}

/// The time now, UTC, ISO 8601 to the second.
pub fn utc_now() -> String {
    let secs =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    iso8601_utc(secs)
}

/// Seconds since the Unix epoch as `YYYY-MM-DDTHH:MM:SSZ` (proleptic Gregorian calendar).
pub fn iso8601_utc(secs: u64) -> String {
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Days to a civil date (H. Hinnant's algorithm), from 0000-03-01.
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!("{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z", rem / 3600, rem % 3600 / 60, rem % 60)
}
