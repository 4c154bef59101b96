//! Adapter choice, device creation and the error scopes that turn wgpu's validation and
//! out-of-memory errors into `Result`s. The only place that creates wgpu devices.
use crate::error::{Error, Result};
use crate::gpu::bind_groups::BindGroupCache;
use crate::gpu::kernels::{layout_entries, Compiled, CompiledModule, Kernel, KernelCache, KernelNeeds};
use crate::gpu::pool::{BufferPool, GpuBuffer, ParamArena};
#[cfg(not(target_arch = "wasm32"))]
use crate::gpu::wait::block_on;
use std::sync::{Arc, Mutex};

/// How to get a Vulkan adapter on a machine without a GPU; shown whenever none is found.
pub const LAVAPIPE_HINT: &str = "On Debian/Ubuntu install Mesa's software Vulkan driver \
(lavapipe): `sudo apt-get install -y mesa-vulkan-drivers libvulkan1`. \
On other systems install a Vulkan, Metal, DX12 or OpenGL driver for your GPU.";

/// What `tgraph adapters` prints about one adapter.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AdapterReport {
    /// The adapter's name.
    pub name: String,
    /// Its backend (Vulkan, Metal, Dx12, Gl).
    pub backend: String,
    /// Discrete, integrated, virtual or CPU.
    pub device_type: String,
    /// The driver's name.
    pub driver: String,
    /// The driver's version text.
    pub driver_info: String,
    /// The PCI bus id (`domain:bus:device.function`) where the driver reports one (empty
    /// otherwise: CPU adapters, some backends): what ties it to the same GPU seen by CUDA
    /// (`nvidia-smi --query-gpu=pci.bus_id`, `torch.cuda.get_device_properties(i).pci_bus_id`).
    pub pci_bus_id: String,
    /// Largest storage binding, in bytes.
    pub max_storage_binding: u64,
    /// Largest buffer, in bytes.
    pub max_buffer_size: u64,
    /// Workgroup memory, in bytes.
    pub max_workgroup_memory: u32,
    /// Invocations per workgroup.
    pub max_invocations_per_workgroup: u32,
    /// Smallest subgroup size (0 when subgroups are not offered).
    pub subgroup_min_size: u32,
    /// Largest subgroup size.
    pub subgroup_max_size: u32,
    /// Whether it has timestamp queries.
    pub timestamps: bool,
    /// Whether it has `shader-f16`.
    pub shader_f16: bool,
}

impl AdapterReport {
    fn new(info: &wgpu::AdapterInfo, limits: &wgpu::Limits, features: wgpu::Features) -> Self {
        AdapterReport {
            name: info.name.clone(),
            backend: format!("{:?}", info.backend),
            device_type: format!("{:?}", info.device_type),
            driver: info.driver.clone(),
            driver_info: info.driver_info.clone(),
            pci_bus_id: info.device_pci_bus_id.clone(),
            max_storage_binding: limits.max_storage_buffer_binding_size,
            max_buffer_size: limits.max_buffer_size,
            max_workgroup_memory: limits.max_compute_workgroup_storage_size,
            max_invocations_per_workgroup: limits.max_compute_invocations_per_workgroup,
            subgroup_min_size: info.subgroup_min_size,
            subgroup_max_size: info.subgroup_max_size,
            timestamps: features.contains(wgpu::Features::TIMESTAMP_QUERY),
            shader_f16: features.contains(wgpu::Features::SHADER_F16),
        }
    }

    /// `name (backend)`, the form used to pick an adapter and in error messages.
    pub fn label(&self) -> String {
        format!("{} ({})", self.name, self.backend)
    }
}

/// Variables that give Mesa's Vulkan device-select layer something to select by: a display
/// to ask for its GPU, or the user's own choice (and the layer's own switch).
const DEVICE_SELECT_INPUTS: [&str; 6] =
    ["WAYLAND_DISPLAY", "WAYLAND_SOCKET", "DISPLAY", "DRI_PRIME", "MESA_VK_DEVICE_SELECT", "NODEVICE_SELECT"];

/// On a machine without a display, turns Mesa's Vulkan device-select layer off for this
/// process (`NODEVICE_SELECT=1`); does nothing when any of its inputs is set.
///
/// The layer only reorders adapters so that the display's GPU comes first, which tgraph does
/// not rely on (it ranks adapters itself). But Mesa releases before 23.1 ask libwayland for
/// a compositor whenever a program enables Wayland surfaces, as wgpu's Vulkan backend does,
/// and without one libwayland prints `error: XDG_RUNTIME_DIR is invalid or not set in the
/// environment.` twice per adapter enumeration, which reads as a failure.
///
/// # Safety
/// Sets an environment variable: call it before the program starts threads or anything that
/// may read the environment concurrently (first thing in `main`).
pub unsafe fn quiet_device_select_without_display() {
    if DEVICE_SELECT_INPUTS.iter().all(|v| std::env::var_os(v).is_none()) {
        std::env::set_var("NODEVICE_SELECT", "1");
    }
}

fn instance() -> wgpu::Instance {
    // Honours WGPU_BACKEND (and wgpu's debug/validation variables) like every wgpu program.
    wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env())
}

async fn all_adapters(instance: &wgpu::Instance) -> Vec<wgpu::Adapter> {
    let backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::all());
    instance.enumerate_adapters(backends).await
}

/// Every adapter wgpu can see (after WGPU_BACKEND filtering). In a browser: the one adapter
/// `navigator.gpu` offers.
pub async fn list_adapters_async() -> Vec<AdapterReport> {
    let inst = instance();
    all_adapters(&inst)
        .await
        .iter()
        .map(|a| AdapterReport::new(&a.get_info(), &a.limits(), a.features()))
        .collect()
}

/// The index in [`list_adapters_async`]'s list of the adapter [`AdapterChoice::Best`] opens.
pub async fn best_adapter_index_async() -> Option<usize> {
    let inst = instance();
    let adapters = all_adapters(&inst).await;
    (0..adapters.len()).min_by_key(|&i| rank(&adapters[i].get_info()))
}

/// [`best_adapter_index_async`], waiting for it (native only).
#[cfg(not(target_arch = "wasm32"))]
pub fn best_adapter_index() -> Option<usize> {
    block_on(best_adapter_index_async())
}

/// [`list_adapters_async`], waiting for it (native only).
#[cfg(not(target_arch = "wasm32"))]
pub fn list_adapters() -> Vec<AdapterReport> {
    block_on(list_adapters_async())
}

/// The adapter an engine opens for `choice`, with the instance that enumerated it (keep it
/// alive as long as the adapter): by index, by a substring of its name or of its
/// `name (backend)` label (case-insensitive), or the best one (discrete, integrated,
/// virtual, then CPU; Vulkan first). Only wgpu's own variables are read here (`WGPU_BACKEND`
/// narrows the backends, as in every wgpu program); [`AdapterChoice::from_env`] is where a
/// caller that wants `WGPU_ADAPTER_NAME` reads it. For a host that opens
/// the device itself and shares it (`Engine::from_device`), e.g. tgraph-burn.
#[cfg(not(target_arch = "wasm32"))]
pub fn select_adapter(choice: &AdapterChoice) -> Result<(wgpu::Instance, wgpu::Adapter)> {
    block_on(select_adapter_async(choice))
}

/// [`select_adapter`] as a future (the form that also runs in a browser).
pub async fn select_adapter_async(choice: &AdapterChoice) -> Result<(wgpu::Instance, wgpu::Adapter)> {
    let (instance, adapter, _) = select_adapter_indexed(choice).await?;
    Ok((instance, adapter))
}

/// [`select_adapter_async`], with the adapter's position in the list.
async fn select_adapter_indexed(choice: &AdapterChoice) -> Result<(wgpu::Instance, wgpu::Adapter, usize)> {
    let inst = instance();
    let mut adapters = all_adapters(&inst).await;
    if adapters.is_empty() {
        return Err(Error::NoAdapter { hint: LAVAPIPE_HINT.to_string() });
    }
    // The same labels as `tgraph adapters` prints and `AdapterReport::label` gives.
    let labels: Vec<String> = adapters
        .iter()
        .map(|a| AdapterReport::new(&a.get_info(), &a.limits(), a.features()).label())
        .collect();
    let wanted = match choice {
        AdapterChoice::Named(n) => Some(n.clone()),
        AdapterChoice::Best | AdapterChoice::Index(_) => None,
    };
    let pos = if let AdapterChoice::Index(k) = choice {
        (*k < adapters.len())
            .then_some(*k)
            .ok_or_else(|| Error::AdapterNotFound { requested: format!("#{k}"), available: labels.clone() })?
    } else if let Some(name) = wanted {
        // The best of those whose label or driver (`Mesa 22.3`, say: two lavapipes share a
        // name) contains it.
        let needle = name.to_lowercase();
        let matches = |i: usize| {
            labels[i].to_lowercase().contains(&needle)
                || adapters[i].get_info().driver_info.to_lowercase().contains(&needle)
        };
        match (0..adapters.len()).filter(|&i| matches(i)).min_by_key(|&i| rank(&adapters[i].get_info())) {
            Some(p) => p,
            None => {
                // With their drivers: two lavapipes share a label.
                let available = (0..adapters.len())
                    .map(|i| format!("{} [{}]", labels[i], adapters[i].get_info().driver_info))
                    .collect();
                return Err(Error::AdapterNotFound { requested: name, available });
            }
        }
    } else {
        (0..adapters.len())
            .min_by_key(|&i| rank(&adapters[i].get_info()))
            .ok_or_else(|| Error::NoAdapter { hint: LAVAPIPE_HINT.to_string() })?
    };
    Ok((inst, adapters.swap_remove(pos), pos))
}

/// How good an adapter is for tgraph, lower first: its type, its backend, then the newer Mesa
/// (a machine can have two lavapipes with one name: Debian 12's Mesa 22.3 and the Mesa 25
/// scripts/install-lavapipe.sh adds beside it, which runs tgraph about twice as fast).
fn rank(info: &wgpu::AdapterInfo) -> (u8, u8, std::cmp::Reverse<[u32; 3]>) {
    let ty = match info.device_type {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Cpu => 3,
        wgpu::DeviceType::Other => 4,
    };
    // Vulkan first: it is where lavapipe's compute path is mature.
    let backend = match info.backend {
        wgpu::Backend::Vulkan => 0,
        wgpu::Backend::Metal => 1,
        wgpu::Backend::Dx12 => 2,
        wgpu::Backend::Gl => 3,
        _ => 4,
    };
    (ty, backend, std::cmp::Reverse(mesa_version(&info.driver_info)))
}

/// The Mesa version in a driver string (`Mesa 25.0.7-2~bpo12+1 (LLVM 15.0.6)` → 25.0.7), or
/// 0.0.0 for another driver.
pub(crate) fn mesa_version(driver_info: &str) -> [u32; 3] {
    let Some(rest) = driver_info.split("Mesa ").nth(1) else { return [0; 3] };
    let digits: String = rest.chars().take_while(|c| c.is_ascii_digit() || *c == '.').collect();
    let mut v = [0u32; 3];
    for (slot, part) in v.iter_mut().zip(digits.split('.')) {
        *slot = part.parse().unwrap_or(0);
    }
    v
}

/// Which adapter to open.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub enum AdapterChoice {
    /// The best adapter: discrete > integrated > virtual > CPU, Vulkan first, the newer Mesa
    /// first among equals.
    #[default]
    Best,
    /// The best adapter whose name, `name (backend)` label or driver (`Mesa 22.3`) contains
    /// this (case-insensitive).
    Named(String),
    /// The n-th adapter of [`list_adapters`].
    Index(usize),
}

impl AdapterChoice {
    /// The adapter `WGPU_ADAPTER_NAME` names (as [`AdapterChoice::Named`]) if it is set and not
    /// empty, else the best one: for binaries and tests, which read their environment; the
    /// library itself reads it nowhere else.
    pub fn from_env() -> Self {
        Self::from_vars(|k| std::env::var(k).ok())
    }

    /// [`AdapterChoice::from_env`] over any source of variables.
    pub fn from_vars(var: impl Fn(&str) -> Option<String>) -> Self {
        match var("WGPU_ADAPTER_NAME").filter(|v| !v.trim().is_empty()) {
            Some(name) => AdapterChoice::Named(name),
            None => AdapterChoice::Best,
        }
    }
}

/// Which kernels an engine runs: the one switch users see (`--kernels`, `TGRAPH_KERNELS`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Kernels {
    /// The adapter's natural path: the CPU-tuned kernels on CPU implementations, else portable.
    #[default]
    Auto,
    /// The portable kernels, whatever the adapter.
    Portable,
    /// The CPU-tuned kernels, in the subgroup form where the adapter has 8-wide subgroups and
    /// the no-subgroup form otherwise.
    Cpu,
}

impl std::str::FromStr for Kernels {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim() {
            "auto" => Ok(Kernels::Auto),
            "portable" => Ok(Kernels::Portable),
            "cpu" => Ok(Kernels::Cpu),
            other => Err(Error::InvalidInput(format!("kernels {other:?}: expected portable, cpu or auto"))),
        }
    }
}

/// The portable path's dense-layer kernels (chosen from the limits, `ops::linear`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum PortableGemm {
    /// Workgroup-tiled: 64 × 64 tiles of C, K-steps of 16, 16 × 16 invocations of 4 × 4
    /// outputs (shaders/linear_tiled.wgsl).
    Tiled256,
    /// The same tiles with 16 × 8 invocations of 8 × 4 outputs.
    Tiled128,
    /// The strided kernel without workgroup memory: 32 × 32 tiles, 8 × 8 invocations of 4 × 4.
    Strided,
}

/// Choices of an engine handle between kernels that give the same results, for tests and
/// benchmarks that compare them. They travel with the handle ([`Engine::with_overrides`]):
/// every command recorded through it, and every head, tape or op holding it, uses them, and
/// nothing else does. The default overrides nothing.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub struct KernelOverrides {
    /// The portable path's dense-layer kernel (`None`: from the limits). On the CPU-tuned
    /// paths it replaces the strided fallback for the shapes their kernels do not take.
    pub portable_gemm: Option<PortableGemm>,
    /// Split-K slices the portable path's products are forced into (1: never split; `None`:
    /// the split-K rule).
    pub splits: Option<usize>,
    /// The ops with a scalar and a vec4 module (the pair kernels, the fused decode + loss,
    /// the tiled products) always take the scalar one (both give the same bits).
    pub scalar_loads: bool,
}

/// Which dense-layer kernels an engine runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum LinearPath {
    /// The strided 4×4 register-tile kernel: any shape, any adapter.
    Portable,
    /// Kernels generated for CPU Vulkan implementations with 8-wide subgroups (llvmpipe).
    CpuSubgroup,
    /// The same design without subgroup operations (e.g. llvmpipe through OpenGL).
    CpuNoSubgroup,
}

impl LinearPath {
    /// The path as `TGRAPH_LINEAR` names it (what [`str::parse`] reads back).
    pub fn as_str(self) -> &'static str {
        match self {
            LinearPath::Portable => "portable",
            LinearPath::CpuSubgroup => "cpu",
            LinearPath::CpuNoSubgroup => "cpu-nosg",
        }
    }
}

impl std::str::FromStr for LinearPath {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim() {
            "portable" => Ok(LinearPath::Portable),
            "cpu" => Ok(LinearPath::CpuSubgroup),
            "cpu-nosg" => Ok(LinearPath::CpuNoSubgroup),
            other => {
                Err(Error::InvalidInput(format!("linear path {other:?}: expected portable, cpu or cpu-nosg")))
            }
        }
    }
}

/// Which of the CPU kernels' two compiled forms to use (see `shaders/linear_cpu.rs`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum KernelTier {
    /// Short reduction blocks: compile in about a second.
    Quick,
    /// Long blocks: faster, compile for several seconds.
    Best,
    /// Quick until Best has compiled in the background, then Best (bitwise the same results).
    Auto,
}

impl std::str::FromStr for KernelTier {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s.trim() {
            "quick" => Ok(KernelTier::Quick),
            "best" => Ok(KernelTier::Best),
            "auto" => Ok(KernelTier::Auto),
            other => Err(Error::InvalidInput(format!("kernel tier {other:?}: expected quick, best or auto"))),
        }
    }
}

/// The limits an engine asks its device for.
#[derive(Clone, Debug, Default)]
pub enum LimitsRequest {
    /// WebGPU's defaults (`wgpu::Limits::default()`): what every WebGPU implementation
    /// offers, so a run behaves the same everywhere. Where the adapter offers less (OpenGL ES
    /// downlevel adapters), each limit falls to the adapter's value.
    #[default]
    WebGpuDefault,
    /// Everything the adapter offers (larger storage bindings: bigger batches per chunk).
    Adapter,
    /// These limits, as given (device creation fails if the adapter offers less).
    Explicit(Box<wgpu::Limits>),
}

impl LimitsRequest {
    /// The limits to request from an adapter offering `offered`.
    pub fn resolve(&self, offered: &wgpu::Limits) -> wgpu::Limits {
        match self {
            LimitsRequest::WebGpuDefault => wgpu::Limits::default().or_worse_values_from(offered),
            LimitsRequest::Adapter => offered.clone(),
            LimitsRequest::Explicit(l) => (**l).clone(),
        }
    }
}

/// Optional tweaks for opening an engine.
#[derive(Clone, Debug, Default)]
pub struct EngineOptions {
    /// Which adapter to open.
    pub adapter: AdapterChoice,
    /// Pretend the adapter's max storage binding is this small (bytes); tests chunking.
    pub max_binding_override: Option<u64>,
    /// Which kernels to run (default: chosen from the adapter).
    pub kernels: Kernels,
    /// Force one dense-layer path; overrides `kernels` for the dense layers (for tests and
    /// benchmarks of one path).
    pub linear: Option<LinearPath>,
    /// Force a kernel tier (default `Auto`).
    pub tier: Option<KernelTier>,
    /// The device limits to request (default WebGPU's).
    pub limits: LimitsRequest,
    /// Kernel choices for tests and benchmarks ([`Engine::with_overrides`] sets them on a
    /// handle of an engine already open).
    pub overrides: KernelOverrides,
}

/// The environment variables [`EngineOptions::with_vars`] maps, in the order it reads them.
pub const ENGINE_VARS: [&str; 3] = ["TGRAPH_KERNELS", "TGRAPH_LINEAR", "TGRAPH_KERNEL_TIER"];

impl EngineOptions {
    /// These options with the settings named by variables (the CLI, the Python package and
    /// the tests pass `|k| std::env::var(k).ok()`; the library itself reads no environment):
    /// `TGRAPH_KERNELS=portable|cpu|auto`, `TGRAPH_LINEAR=portable|cpu|cpu-nosg`,
    /// `TGRAPH_KERNEL_TIER=quick|best|auto`. An unset or empty variable leaves its option as
    /// it is; any other value is an error naming the variable. (`TGRAPH_FUSED` is the head's:
    /// `HeadOptions::with_vars`.)
    pub fn with_vars(mut self, var: impl Fn(&str) -> Option<String>) -> Result<Self> {
        let get = |name: &str| var(name).filter(|v| !v.trim().is_empty());
        let named = |name: &str, e: Error| match e {
            Error::InvalidInput(m) => Error::InvalidInput(format!("{name}: {m}")),
            e => e,
        };
        if let Some(v) = get("TGRAPH_KERNELS") {
            self.kernels = v.parse().map_err(|e| named("TGRAPH_KERNELS", e))?;
        }
        if let Some(v) = get("TGRAPH_LINEAR") {
            self.linear = Some(v.parse().map_err(|e| named("TGRAPH_LINEAR", e))?);
        }
        if let Some(v) = get("TGRAPH_KERNEL_TIER") {
            self.tier = Some(v.parse().map_err(|e| named("TGRAPH_KERNEL_TIER", e))?);
        }
        Ok(self)
    }
}

/// Whether the adapter runs subgroups of exactly 8 invocations, which the CPU kernels'
/// subgroup form is written for (one subgroup per workgroup of 8).
fn eight_wide_subgroups(info: &wgpu::AdapterInfo, features: wgpu::Features) -> bool {
    features.contains(wgpu::Features::SUBGROUP) && info.subgroup_min_size == 8 && info.subgroup_max_size == 8
}

impl LinearPath {
    /// The dense-layer path `kernels` asks for on this adapter.
    fn choose(kernels: Kernels, info: &wgpu::AdapterInfo, features: wgpu::Features) -> Self {
        let cpu = if eight_wide_subgroups(info, features) {
            LinearPath::CpuSubgroup
        } else {
            LinearPath::CpuNoSubgroup
        };
        match kernels {
            Kernels::Portable => LinearPath::Portable,
            Kernels::Cpu => cpu,
            Kernels::Auto if info.device_type == wgpu::DeviceType::Cpu => cpu,
            Kernels::Auto => LinearPath::Portable,
        }
    }
}

pub(crate) struct Inner {
    /// The adapter's position in [`list_adapters`]' list (None for a host's device).
    pub index: Option<usize>,
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub report: AdapterReport,
    /// The adapter's backend: `BrowserWebGpu` gets the WGSL a WebGPU implementation takes
    /// (`Family::webgpu_source`), every other backend naga's.
    pub backend: wgpu::Backend,
    pub features: wgpu::Features,
    pub limits: wgpu::Limits,
    pub max_binding: u64,
    pub linear: LinearPath,
    pub tier: KernelTier,
    pub kernels: KernelCache,
    /// A 16-byte storage buffer for binding slots a dispatch leaves unused where their
    /// buffer would alias another slot's (`Commands::without_aliasing`).
    pub unused: Arc<GpuBuffer>,
    pub bind_groups: BindGroupCache,
    pub pool: BufferPool,
    pub params_arena: ParamArena,
    /// Set by the device-lost callback (only on devices the engine created itself); every
    /// later call fails with `DeviceLost`.
    pub lost: Arc<Mutex<Option<String>>>,
    /// Errors no scope caught (only for devices the engine created itself).
    pub uncaptured: Arc<Mutex<Option<String>>>,
}

/// A wgpu device and queue with tgraph's pipelines and buffer pool. Cheap to clone.
#[derive(Clone)]
pub struct Engine {
    pub(crate) inner: Arc<Inner>,
    overrides: KernelOverrides,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine").field("adapter", &self.inner.report.label()).finish()
    }
}

/// A device as tgraph opened it (or as the host lent it): its handles, the features and
/// limits it runs with, and the slots its uncaptured-error and device-lost callbacks fill.
struct Opened {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    features: wgpu::Features,
    limits: wgpu::Limits,
    uncaptured: Arc<Mutex<Option<String>>>,
    lost: Arc<Mutex<Option<String>>>,
    /// Its position in [`list_adapters`]' list, where the engine chose it.
    index: Option<usize>,
}

// The blocking constructors: native only, each a wrapper over its future.
#[cfg(not(target_arch = "wasm32"))]
impl Engine {
    /// Opens the best adapter ([`AdapterChoice::Best`]) with the default options.
    pub fn new() -> Result<Engine> {
        Self::with_options(EngineOptions::default())
    }

    /// Opens the first adapter whose name contains `name` (case-insensitive).
    pub fn with_adapter_name(name: &str) -> Result<Engine> {
        Self::with_options(EngineOptions {
            adapter: AdapterChoice::Named(name.to_string()),
            ..Default::default()
        })
    }

    /// An engine on the adapter and with the kernel choices `opts` names.
    pub fn with_options(opts: EngineOptions) -> Result<Engine> {
        block_on(Self::with_options_async(opts))
    }
}

impl Engine {
    /// [`Engine::with_options`] as a future: the form that also runs in a browser, where the
    /// adapter and the device arrive only after the page's code has yielded.
    pub async fn with_options_async(opts: EngineOptions) -> Result<Engine> {
        let (_instance, adapter, index) = select_adapter_indexed(&opts.adapter).await?;
        Self::open(&adapter, &opts, index).await
    }

    async fn open(adapter: &wgpu::Adapter, opts: &EngineOptions, index: usize) -> Result<Engine> {
        let info = adapter.get_info();
        let wanted = wgpu::Features::TIMESTAMP_QUERY
            | wgpu::Features::TIMESTAMP_QUERY_INSIDE_ENCODERS
            | wgpu::Features::TIMESTAMP_QUERY_INSIDE_PASSES
            | wgpu::Features::SUBGROUP;
        let features = adapter.features() & wanted;
        // WebGPU's defaults unless the caller asks for more: every kernel fits them (each
        // pipeline is checked against the device's limits when it is created).
        let limits = opts.limits.resolve(&adapter.limits());
        let desc = wgpu::DeviceDescriptor {
            label: Some("tgraph"),
            required_features: features,
            required_limits: limits.clone(),
            ..Default::default()
        };
        let (device, queue) = adapter
            .request_device(&desc)
            .await
            .map_err(|e| Error::RequestDevice { adapter: info.name.clone(), msg: e.to_string() })?;
        let uncaptured = Arc::new(Mutex::new(None));
        let sink = uncaptured.clone();
        device.on_uncaptured_error(Arc::new(move |e: wgpu::Error| {
            if let Ok(mut slot) = sink.lock() {
                slot.get_or_insert_with(|| e.to_string());
            }
        }));
        let lost = Arc::new(Mutex::new(None));
        let sink = lost.clone();
        device.set_device_lost_callback(move |reason, msg| {
            // wgpu 30 calls this for a lost device (Unknown) and after `destroy` (Destroyed),
            // both the end of the engine. Older wgpu also called it with ReplacedCallback and
            // Dropped, which are no loss: the match is exhaustive so that a reason a later
            // wgpu adds is decided here rather than recorded as a loss unseen.
            match reason {
                wgpu::DeviceLostReason::Unknown | wgpu::DeviceLostReason::Destroyed => {
                    if let Ok(mut slot) = sink.lock() {
                        slot.get_or_insert_with(|| format!("{reason:?}: {msg}"));
                    }
                }
            }
        });
        Self::assemble(
            Opened { device, queue, info, features, limits, uncaptured, lost, index: Some(index) },
            opts,
        )
    }

    /// Wraps a device the host already owns, so that tgraph shares its buffers.
    ///
    /// The device's callbacks stay the host's: tgraph installs neither an uncaptured-error
    /// handler nor a device-lost callback (wgpu keeps one of each per device, and setting
    /// one drops the host's). All of tgraph's work runs inside error scopes, so its errors
    /// still come back as `Result`s; a device the host loses or destroys makes tgraph's
    /// next call fail, and telling the host model about the loss is the host's callback's
    /// job. Timestamp queries and subgroups are used only if the host enabled those features;
    /// the default features and limits are enough.
    pub fn from_device(device: wgpu::Device, queue: wgpu::Queue) -> Result<Engine> {
        let info = device.adapter_info();
        let features = device.features();
        let limits = device.limits();
        let (uncaptured, lost) = (Arc::new(Mutex::new(None)), Arc::new(Mutex::new(None)));
        Self::assemble(
            Opened { device, queue, info, features, limits, uncaptured, lost, index: None },
            &EngineOptions::default(),
        )
    }

    fn assemble(opened: Opened, opts: &EngineOptions) -> Result<Engine> {
        let Opened { device, queue, info, features, limits, uncaptured, lost, index } = opened;
        let report = AdapterReport::new(&info, &limits, features);
        let mut max_binding = (limits.max_storage_buffer_binding_size).min(limits.max_buffer_size);
        if let Some(cap) = opts.max_binding_override {
            max_binding = max_binding.min(cap);
        }
        let mut linear = opts.linear.unwrap_or(LinearPath::choose(opts.kernels, &info, features));
        // The subgroup kernels broadcast from lanes 0..8: with narrower subgroups (SwiftShader's
        // are 4 wide) they compute wrong results, so a forced `CpuSubgroup` falls back too.
        if linear == LinearPath::CpuSubgroup && !eight_wide_subgroups(&info, features) {
            linear = LinearPath::CpuNoSubgroup;
        }
        let tier = opts.tier.unwrap_or(KernelTier::Auto);
        let pool = BufferPool::default();
        // Kept, not pooled: taking it changes no buffer a step gets (src/gpu/pool.rs).
        let unused = pool.kept(&device, 16, wgpu::BufferUsages::STORAGE, limits.max_buffer_size)?;
        Ok(Engine {
            overrides: opts.overrides,
            inner: Arc::new(Inner {
                index,
                device,
                queue,
                report,
                backend: info.backend,
                features,
                limits,
                max_binding,
                linear,
                tier,
                kernels: KernelCache::default(),
                unused,
                bind_groups: BindGroupCache::default(),
                pool,
                params_arena: Default::default(),
                lost,
                uncaptured,
            }),
        })
    }

    /// A handle on the same device, pipelines, buffer pool and caches whose commands use
    /// `overrides` (and the handle's heads, tapes and ops with it); `self` keeps its own.
    pub fn with_overrides(&self, overrides: KernelOverrides) -> Engine {
        Engine { inner: self.inner.clone(), overrides }
    }
    /// The kernel choices this handle overrides.
    pub fn overrides(&self) -> KernelOverrides {
        self.overrides
    }

    /// The wgpu device.
    pub fn device(&self) -> &wgpu::Device {
        &self.inner.device
    }
    /// Its queue.
    pub fn queue(&self) -> &wgpu::Queue {
        &self.inner.queue
    }
    /// What the adapter is and offers.
    pub fn adapter(&self) -> &AdapterReport {
        &self.inner.report
    }
    /// The choice that opens this engine's adapter again (another engine on it, with other
    /// kernels, say): its index in the list, or its label for a host's device. Two adapters
    /// can share a label (two lavapipes), an index cannot.
    pub fn same_adapter(&self) -> AdapterChoice {
        match self.inner.index {
            Some(k) => AdapterChoice::Index(k),
            None => AdapterChoice::Named(self.inner.report.label()),
        }
    }
    /// The device's limits (as requested).
    pub fn limits(&self) -> &wgpu::Limits {
        &self.inner.limits
    }
    /// The device's features.
    pub fn features(&self) -> wgpu::Features {
        self.inner.features
    }
    /// Largest buffer binding (bytes) the engine will use; batches beyond it are chunked.
    pub fn max_binding(&self) -> u64 {
        self.inner.max_binding
    }
    /// The dense-layer kernels this engine runs.
    pub fn linear_path(&self) -> LinearPath {
        self.inner.linear
    }
    /// Which compiled form of the CPU GEMM kernels this engine uses.
    pub fn kernel_tier(&self) -> KernelTier {
        self.inner.tier
    }
    /// Whether GPU timestamp queries can time passes.
    pub fn has_timestamps(&self) -> bool {
        self.inner.features.contains(wgpu::Features::TIMESTAMP_QUERY)
    }
    /// The placeholder a dispatch binds at a storage slot it leaves unused (see
    /// `Commands::without_aliasing`).
    pub(crate) fn unused_slot(&self) -> Arc<GpuBuffer> {
        self.inner.unused.clone()
    }
    /// Number of GPU buffers created so far (a warmed-up step adds none).
    pub fn buffers_created(&self) -> u64 {
        self.inner.pool.created()
    }
    /// Number of bind groups created so far (a warmed-up step adds none: they are cached).
    pub fn bind_groups_created(&self) -> u64 {
        self.inner.bind_groups.created()
    }
    /// Bind groups the engine's cache holds now (at most 4 096; none over a host's buffer).
    pub fn bind_groups_cached(&self) -> usize {
        self.inner.bind_groups.cached()
    }
    /// Number of queue submissions made so far.
    pub fn submissions(&self) -> u64 {
        self.inner.pool.submissions()
    }
    /// Bytes written from the host into GPU buffers so far (`Engine::write`: host features,
    /// targets, masks, loaded parameters and the dispatch parameters). A step with features
    /// in a device buffer writes exactly `N · D · 4` bytes fewer than the same step with
    /// host features.
    pub fn bytes_uploaded(&self) -> u64 {
        self.inner.pool.uploaded()
    }

    /// Whether the device was lost (on devices the engine created itself: the device-lost
    /// callback fired). Every call of a lost engine fails with `Error::DeviceLost`.
    pub fn is_lost(&self) -> bool {
        self.inner.lost.lock().map(|s| s.is_some()).unwrap_or(true)
    }

    /// Whether two handles share one device (clones of one engine).
    pub fn same_device(&self, other: &Engine) -> bool {
        std::sync::Arc::ptr_eq(&self.inner, &other.inner)
    }

    /// Fails if the device was lost or an uncaught error was recorded.
    pub(crate) fn check_alive(&self) -> Result<()> {
        if let Some(msg) = self.inner.lost.lock().ok().and_then(|s| s.clone()) {
            return Err(Error::DeviceLost { msg });
        }
        if let Some(msg) = self.inner.uncaptured.lock().ok().and_then(|mut s| s.take()) {
            return Err(Error::Validation { op: "earlier GPU work".into(), msg });
        }
        Ok(())
    }

    /// Runs `f` inside out-of-memory and validation error scopes and turns what they catch
    /// into an `Error` naming `op`. wgpu would otherwise panic or report asynchronously.
    pub(crate) fn scoped<T>(&self, op: &str, f: impl FnOnce() -> T) -> Result<T> {
        self.check_alive()?;
        let device = &self.inner.device;
        let oom = device.push_error_scope(wgpu::ErrorFilter::OutOfMemory);
        let val = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let out = f();
        #[cfg(target_arch = "wasm32")]
        return self.defer_scoped(op, out, val, oom);
        #[cfg(not(target_arch = "wasm32"))]
        return self.finish_scoped(op, out, block_on(val.pop()), block_on(oom.pop()));
    }

    /// In a browser the scopes' errors arrive only after the page's code yields: they are
    /// recorded like uncaptured errors and fail the next call (at the latest the next
    /// readback, which awaits the GPU).
    #[cfg(target_arch = "wasm32")]
    fn defer_scoped<T>(
        &self,
        op: &str,
        out: T,
        val: wgpu::ErrorScopeGuard,
        oom: wgpu::ErrorScopeGuard,
    ) -> Result<T> {
        let sink = self.inner.uncaptured.clone();
        let op = op.to_string();
        // Popped now, in stack order; only their answers are awaited later.
        let (val_err, oom_err) = (val.pop(), oom.pop());
        wasm_bindgen_futures::spawn_local(async move {
            let (val_err, oom_err) = (val_err.await, oom_err.await);
            if let Some(e) = oom_err.or(val_err) {
                if let Ok(mut slot) = sink.lock() {
                    slot.get_or_insert_with(|| format!("{op}: {e}"));
                }
            }
        });
        Ok(out)
    }

    /// Natively the popped scopes are ready at once.
    #[cfg(not(target_arch = "wasm32"))]
    fn finish_scoped<T>(
        &self,
        op: &str,
        out: T,
        val_err: Option<wgpu::Error>,
        oom_err: Option<wgpu::Error>,
    ) -> Result<T> {
        if let Some(e) = oom_err {
            return Err(Error::OutOfMemory { op: op.to_string(), msg: e.to_string() });
        }
        if let Some(e) = val_err {
            return Err(Error::Validation { op: op.to_string(), msg: e.to_string() });
        }
        self.check_alive()?;
        Ok(out)
    }

    /// Blocks until all submitted work is done (natively; in a browser it returns at once,
    /// and awaiting a readback is what waits).
    pub fn wait(&self) -> Result<()> {
        self.inner
            .device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| Error::Readback(format!("waiting for the GPU: {e}")))?;
        self.check_alive()
    }
}

// ---- buffers ---------------------------------------------------------------------------

impl Engine {
    /// A pooled storage buffer of `bytes` bytes.
    pub fn storage(&self, bytes: u64) -> Result<Arc<GpuBuffer>> {
        self.buffer(
            bytes,
            wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
        )
    }

    pub(crate) fn buffer(&self, bytes: u64, usage: wgpu::BufferUsages) -> Result<Arc<GpuBuffer>> {
        if usage.contains(wgpu::BufferUsages::STORAGE) && bytes > self.max_binding() {
            return Err(Error::TooLarge { what: "storage buffer".into(), bytes, limit: self.max_binding() });
        }
        let max = self.limits().max_buffer_size;
        self.scoped("create buffer", || self.inner.pool.get(self.device(), bytes, usage, max))?
    }

    /// Uploads `data` into a pooled storage buffer.
    pub fn upload<T: bytemuck::Pod>(&self, data: &[T]) -> Result<Arc<GpuBuffer>> {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        let buf = self.storage(bytes.len() as u64)?;
        self.write(&buf, 0, data)?;
        Ok(buf)
    }

    /// A storage buffer of `bytes` bytes of its own, outside the pool: for state that lives
    /// across steps (parameters, optimizer state, layout indices). Taking one changes no
    /// pooled buffer a step gets, so the bind groups cached for the steps still hit
    /// (src/gpu/pool.rs); dropping it releases it.
    pub fn storage_kept(&self, bytes: u64) -> Result<Arc<GpuBuffer>> {
        if bytes > self.max_binding() {
            return Err(Error::TooLarge { what: "storage buffer".into(), bytes, limit: self.max_binding() });
        }
        let usage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST;
        let max = self.limits().max_buffer_size;
        self.scoped("create buffer", || self.inner.pool.kept(self.device(), bytes, usage, max))?
    }

    /// Uploads `data` into a [`Engine::storage_kept`] buffer.
    pub fn upload_kept<T: bytemuck::Pod>(&self, data: &[T]) -> Result<Arc<GpuBuffer>> {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        let buf = self.storage_kept(bytes.len() as u64)?;
        self.write(&buf, 0, data)?;
        Ok(buf)
    }

    /// Writes `data` at byte `offset` of `buf` (ordered before the next submission).
    pub fn write<T: bytemuck::Pod>(&self, buf: &GpuBuffer, offset: u64, data: &[T]) -> Result<()> {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        if bytes.is_empty() {
            return Ok(());
        }
        if offset + bytes.len() as u64 > buf.raw().size() {
            return Err(Error::InvalidInput(format!(
                "write of {} bytes at offset {offset} overflows a {}-byte buffer",
                bytes.len(),
                buf.raw().size()
            )));
        }
        // write_buffer needs a multiple of 4 bytes; every tgraph element is 4 bytes wide.
        self.scoped("write buffer", || self.queue().write_buffer(buf.raw(), offset, bytes))?;
        self.inner.pool.count_upload(bytes.len() as u64);
        Ok(())
    }
}

// ---- pipelines -------------------------------------------------------------------------

impl Engine {
    /// Compiles `k` now (normally done on first dispatch).
    pub fn compile(&self, k: Kernel) -> Result<()> {
        self.pipeline(k).map(|_| ())
    }

    /// Which of two equivalent kernels to run, by the engine's tier: with `Auto`, `best` if
    /// it has been compiled, else `quick` — starting `best`'s compilation on a background
    /// thread the first time, so that a slow-to-compile kernel never holds up a step.
    pub(crate) fn choose_tier(&self, quick: Kernel, best: Kernel) -> Result<Kernel> {
        match self.kernel_tier() {
            KernelTier::Quick => return Ok(quick),
            KernelTier::Best => return Ok(best),
            KernelTier::Auto => {}
        }
        let cache = &self.inner.kernels;
        if cache.pipelines.lock().map(|m| m.contains_key(&best)).unwrap_or(false) {
            return Ok(best);
        }
        // A browser compiles pipelines off the page's thread by itself, and wasm has no threads.
        if cfg!(target_arch = "wasm32") {
            return Ok(best);
        }
        let start = cache.background.lock().map(|mut b| b.insert(best)).unwrap_or(false);
        if start {
            let engine = self.clone();
            let spawned = std::thread::Builder::new().name("tgraph-compile".into()).spawn(move || {
                // A failure here only means the quick kernel keeps serving.
                let _ = engine.pipeline(best);
            });
            match spawned {
                Ok(h) => {
                    if let Ok(mut c) = COMPILERS.lock() {
                        c.push(h);
                    }
                }
                Err(_) => return Ok(best),
            }
        }
        Ok(quick)
    }

    /// Waits until every background compilation started so far has finished (benchmarks
    /// call this so they time the best kernels); see [`finish_background_compiles`].
    pub fn finish_background_compiles(&self) {
        finish_background_compiles();
    }

    /// What `k` asks of the device's limits (naga's reflection of its module, made once per
    /// family).
    pub fn kernel_needs(&self, k: Kernel) -> Result<KernelNeeds> {
        let fam = k.family;
        let cached = self.inner.kernels.needs.lock().ok().and_then(|m| m.get(fam.name).cloned());
        let all = match cached {
            Some(all) => all,
            None => {
                let all =
                    Arc::new(fam.needs().map_err(|msg| Error::Shader { module: fam.name.to_string(), msg })?);
                if let Ok(mut m) = self.inner.kernels.needs.lock() {
                    m.insert(fam.name, all.clone());
                }
                all
            }
        };
        all.iter().find(|(name, _)| name == k.entry).map(|(_, n)| *n).ok_or_else(|| Error::Shader {
            module: fam.name.to_string(),
            msg: format!("no entry point {:?}", k.entry),
        })
    }

    /// Fails with [`Error::KernelLimit`] naming the first of the device's limits `k` exceeds.
    pub fn check_kernel_fits(&self, k: Kernel) -> Result<()> {
        let needs = self.kernel_needs(k)?;
        match needs.misfits(self.limits()).first() {
            None => Ok(()),
            Some(&(limit, needs, allowed)) => Err(Error::KernelLimit {
                kernel: k.label(),
                limit: limit.to_string(),
                needs,
                allowed,
                adapter: self.adapter().label(),
            }),
        }
    }

    /// The compiled pipeline of `k`, compiling (and caching) it on first use.
    pub(crate) fn pipeline(&self, k: Kernel) -> Result<Arc<Compiled>> {
        let cache = &self.inner.kernels;
        if let Some(p) = cache.pipelines.lock().ok().and_then(|m| m.get(&k).cloned()) {
            return Ok(p);
        }
        self.check_kernel_fits(k)?;
        let label = k.label();
        let fam = k.family;
        let device = self.device();
        let compiled = {
            let mut modules = cache
                .modules
                .lock()
                .map_err(|_| Error::Poisoned(format!("{label}: the shader module cache")))?;
            match modules.get(fam.name) {
                Some(m) => m.clone(),
                None => {
                    let m = self.scoped(&label, || {
                        let source = match self.inner.backend {
                            wgpu::Backend::BrowserWebGpu => fam.webgpu_source(),
                            _ => fam.source.into(),
                        };
                        let desc = wgpu::ShaderModuleDescriptor {
                            label: Some(fam.name),
                            source: wgpu::ShaderSource::Wgsl(source),
                        };
                        // SAFETY: only the bounds checks are off. Every dispatch goes through
                        // `Commands::dispatch`, which refuses one whose reach (the bytes its
                        // invocations can touch, from the kernel's own index formulas) exceeds
                        // any of its bindings, so no access these checks would clamp can
                        // happen; loop bounding and the integer-division guards stay on.
                        let checks = wgpu::ShaderRuntimeChecks {
                            bounds_checks: false,
                            ..wgpu::ShaderRuntimeChecks::checked()
                        };
                        let module = unsafe { device.create_shader_module_trusted(desc, checks) };
                        let bind_group_layout =
                            device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                                label: Some(fam.name),
                                entries: &layout_entries(fam.layout),
                            });
                        let pipeline_layout =
                            device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                                label: Some(fam.name),
                                bind_group_layouts: &[Some(&bind_group_layout)],
                                immediate_size: 0,
                            });
                        CompiledModule { module, bind_group_layout, pipeline_layout }
                    })?;
                    modules.insert(fam.name, m.clone());
                    m
                }
            }
        };
        let pipeline = self.scoped(&label, || {
            device.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(&label),
                layout: Some(&compiled.pipeline_layout),
                module: &compiled.module,
                entry_point: Some(k.entry),
                compilation_options: wgpu::PipelineCompilationOptions {
                    constants: k.constants(),
                    ..Default::default()
                },
                cache: None,
            })
        })?;
        let compiled = Arc::new(Compiled { pipeline, bind_group_layout: compiled.bind_group_layout });
        if let Ok(mut m) = cache.pipelines.lock() {
            m.insert(k, compiled.clone());
        }
        Ok(compiled)
    }
}

/// The threads compiling kernels in the background, of every engine of the process.
static COMPILERS: Mutex<Vec<std::thread::JoinHandle<()>>> = Mutex::new(Vec::new());

/// Waits until every background compilation any engine of this process has started has
/// finished. A program calls it before it exits: a thread still compiling inside the driver
/// when the process tears down can crash it (Mesa's lavapipe, whose LLVM then runs its exit
/// destructors under the compiler, does so with a segmentation fault now and then under load).
/// The `tgraph` binary and the Python package (at interpreter exit) do.
pub fn finish_background_compiles() {
    let handles: Vec<_> = COMPILERS.lock().map(|mut c| c.drain(..).collect()).unwrap_or_default();
    for h in handles {
        let _ = h.join();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lavapipe(driver_info: &str) -> wgpu::AdapterInfo {
        let mut info = wgpu::AdapterInfo::new(wgpu::DeviceType::Cpu, wgpu::Backend::Vulkan);
        info.name = "llvmpipe (LLVM 15.0.6, 256 bits)".into();
        info.driver = "llvmpipe".into();
        info.driver_info = driver_info.into();
        info
    }

    #[test]
    fn the_newer_mesa_ranks_first_among_equal_adapters() {
        assert_eq!(mesa_version("Mesa 25.0.7-2~bpo12+1 (LLVM 15.0.6)"), [25, 0, 7]);
        assert_eq!(mesa_version("Mesa 22.3.6 (LLVM 15.0.6)"), [22, 3, 6]);
        assert_eq!(mesa_version("4.5 (Core Profile) Mesa 22.3.6"), [22, 3, 6]);
        assert_eq!(mesa_version("NVIDIA 550.54"), [0, 0, 0]);
        let (old, new) =
            (lavapipe("Mesa 22.3.6 (LLVM 15.0.6)"), lavapipe("Mesa 25.0.7-2~bpo12+1 (LLVM 15.0.6)"));
        assert!(rank(&new) < rank(&old));
        // The type and the backend still come first.
        let mut gl = lavapipe("4.5 (Core Profile) Mesa 25.0.7");
        gl.backend = wgpu::Backend::Gl;
        assert!(rank(&old) < rank(&gl));
    }
}
