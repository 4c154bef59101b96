//! Options shared by the commands that run on a GPU adapter.
use tgraph::gpu::{AdapterChoice, EngineOptions, Kernels};
use tgraph::Engine;

#[derive(clap::Args, Clone, Debug, Default)]
pub struct GpuOpts {
    /// Adapter to run on: a substring of its name, of "name (backend)" or of its driver, e.g.
    /// "vulkan", "llvmpipe" or "Mesa 22.3" [default: WGPU_ADAPTER_NAME, else the best adapter].
    #[arg(long)]
    pub adapter: Option<String>,
    #[command(flatten)]
    pub kernels: KernelOpts,
}

/// The kernel switch, for commands that pick their adapters themselves (`bench`).
#[derive(clap::Args, Clone, Debug, Default)]
pub struct KernelOpts {
    /// Which kernels to run: portable, cpu (the CPU-tuned ones) or auto (the CPU-tuned ones
    /// on CPU adapters, else portable) [default: TGRAPH_KERNELS, else auto].
    #[arg(long, value_name = "portable|cpu|auto")]
    pub kernels: Option<Kernels>,
}

impl KernelOpts {
    /// Engine options for `adapter`: the environment's (`TGRAPH_KERNELS`, `TGRAPH_LINEAR`,
    /// `TGRAPH_KERNEL_TIER`, `TGRAPH_FUSED`), then `--kernels` over them.
    pub fn options(&self, adapter: AdapterChoice) -> anyhow::Result<EngineOptions> {
        let mut opts =
            EngineOptions { adapter, ..Default::default() }.with_vars(|k| std::env::var(k).ok())?;
        if let Some(k) = self.kernels {
            opts.kernels = k;
            // The flag names the whole path: a finer TGRAPH_LINEAR does not override it.
            opts.linear = None;
        }
        Ok(opts)
    }
}

impl GpuOpts {
    pub fn engine(&self) -> anyhow::Result<Engine> {
        let adapter = match &self.adapter {
            Some(n) => AdapterChoice::Named(n.clone()),
            None => AdapterChoice::from_env(),
        };
        Ok(Engine::with_options(self.kernels.options(adapter)?)?)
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
