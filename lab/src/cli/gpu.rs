//! Options shared by the commands that run on a GPU adapter.
use tgraph::gpu::{AdapterChoice, EngineOptions};
use tgraph::Engine;

#[derive(clap::Args, Clone, Debug, Default)]
pub struct GpuOpts {
    /// Adapter to run on: a substring of its name or of "name (backend)", e.g. "vulkan" or
    /// "llvmpipe" [default: WGPU_ADAPTER_NAME, else the best adapter].
    #[arg(long)]
    pub adapter: Option<String>,
}

impl GpuOpts {
    pub fn engine(&self) -> anyhow::Result<Engine> {
        let adapter = match &self.adapter {
            Some(n) => AdapterChoice::Named(n.clone()),
            None => AdapterChoice::FromEnv,
        };
        Ok(Engine::with_options(EngineOptions { adapter, ..Default::default() })?)
    }
}

/// A progress bar on stderr (hidden when stderr is not a terminal).
pub fn progress(len: u64, what: &str) -> indicatif::ProgressBar {
    let bar = indicatif::ProgressBar::new(len);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg:>12} [{bar:40}] {pos}/{len} {elapsed_precise} eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}
