//! The device limits the engine asks for (WebGPU's defaults unless asked for more), what each
//! kernel needs (naga's reflection) and the error a kernel that does not fit gives, on a
//! device created with `Limits::downlevel_defaults()`.
mod common;
use common::*;
use tgraph::gpu::{EngineOptions, LimitsRequest};
use tgraph::internals::FAMILIES;
use tgraph::internals::{Kernel, KernelNeeds};
use tgraph::{BatchLayout, Engine, Error, Features, HeadConfig, Repr, StepOptions, TGraphHead};

/// The families that bind more storage buffers than `downlevel_defaults` allows (4 per
/// stage), with how many they bind; docs/engine.md lists the same. (The rest — the
/// element-wise kernels, the pair gathers, the peak probes — fit.)
const DOWNLEVEL_MISFITS: &[(&str, u64)] = &[
    ("adamw", 6),
    ("attention", 6),
    ("decode_loss", 8),
    ("decode_loss_vec4", 8),
    ("l1_loss", 7),
    ("layer_norm", 5),
    ("linear", 5),
    ("linear_cpu", 5),
    ("linear_cpu_nosg", 5),
    ("linear_tiled", 5),
    ("linear_tiled128", 5),
    ("linear_tiled_vec4", 5),
    ("linear_tiled128_vec4", 5),
];

/// Every entry point of every family, with its needs.
fn all_kernels() -> Vec<(Kernel, KernelNeeds)> {
    FAMILIES
        .iter()
        .flat_map(|fam| {
            let needs = fam.needs().unwrap_or_else(|e| panic!("{}: {e}", fam.name));
            needs.into_iter().map(move |(entry, n)| {
                let entry: &'static str = Box::leak(entry.into_boxed_str());
                (Kernel::new(fam, entry), n)
            })
        })
        .collect()
}

fn engine_with(limits: LimitsRequest) -> Engine {
    quiet_display_probe();
    Engine::with_options(EngineOptions { limits, ..engine_options() }).unwrap()
}

#[test]
fn the_engine_requests_webgpu_default_limits_unless_asked_for_more() {
    let default = wgpu::Limits::default();
    let e = engine();
    let offered = e.adapter().max_storage_binding;
    assert_eq!(
        e.limits().max_storage_buffer_binding_size,
        default.max_storage_buffer_binding_size.min(offered),
        "the test engine (the one the parity fixtures run on) does not have WebGPU's limits"
    );
    assert_eq!(e.limits().max_storage_buffers_per_shader_stage, default.max_storage_buffers_per_shader_stage);
    assert_eq!(e.limits().max_compute_workgroup_storage_size, default.max_compute_workgroup_storage_size);
    assert_eq!(e.max_binding(), e.limits().max_storage_buffer_binding_size.min(e.limits().max_buffer_size));
    let all = engine_with(LimitsRequest::Adapter);
    assert_eq!(all.limits().max_storage_buffer_binding_size, offered, "LimitsRequest::Adapter");
}

#[test]
fn every_kernel_states_its_needs_and_fits_webgpu_default_limits() {
    let default = wgpu::Limits::default();
    for (k, needs) in all_kernels() {
        assert!(needs.invocations() >= 1, "{k:?}: no workgroup size");
        assert_eq!(needs.storage_buffers, k.family.storage_buffers(), "{k:?}");
        let misfits = needs.misfits(&default);
        assert!(misfits.is_empty(), "{k:?} does not fit WebGPU's default limits: {misfits:?}");
    }
    // The reflection sees what each entry point uses: the decode + loss binds 8 storage
    // buffers and runs 64 invocations; its main entry keeps red (3072 f32s), dys (48) and
    // lossr (16) in workgroup memory, the prediction entry red alone, the total tot (64).
    let decode = tgraph::internals::family("decode_loss").unwrap();
    let needs = decode.needs().unwrap();
    let of = |entry: &str| needs.iter().find(|(n, _)| n == entry).unwrap_or_else(|| panic!("{needs:?}")).1;
    assert_eq!((of("decode_loss").storage_buffers, of("decode_loss").invocations()), (8, 64));
    assert_eq!(of("decode_loss").workgroup_bytes, 4 * (3072 + 48 + 16));
    assert_eq!(of("decode_predict").workgroup_bytes, 4 * 3072);
    assert_eq!(of("decode_loss_total").workgroup_bytes, 4 * 64);
}

#[test]
fn on_downlevel_limits_exactly_the_documented_kernels_fail_with_one_line_naming_the_limit() {
    let down = wgpu::Limits::downlevel_defaults();
    let e = engine_with(LimitsRequest::Explicit(Box::new(down.clone())));
    assert_eq!(e.limits().max_storage_buffers_per_shader_stage, 4);
    let mut misfits: Vec<(&str, u64)> = Vec::new();
    for (k, needs) in all_kernels() {
        if !e.features().contains(k.family.requires) {
            continue;
        }
        let result = e.compile(k);
        if needs.misfits(&down).is_empty() {
            result.unwrap_or_else(|err| panic!("{k:?} fits downlevel limits but failed: {err}"));
            continue;
        }
        let err = result.expect_err(&format!("{k:?} exceeds downlevel limits but compiled"));
        let msg = err.to_string();
        assert!(matches!(err, Error::KernelLimit { .. }), "{k:?}: {msg}");
        let want = format!(
            "kernel {} needs max_storage_buffers_per_shader_stage = {} but the device on {} allows 4",
            k.label(),
            needs.storage_buffers,
            e.adapter().label()
        );
        assert_eq!(msg, want);
        assert_eq!(msg.lines().count(), 1, "{msg}");
        if !misfits.iter().any(|(f, _)| *f == k.family.name) {
            misfits.push((k.family.name, needs.storage_buffers as u64));
        }
    }
    misfits.sort();
    // Of those, the families this device can build at all (GL offers no subgroups, so no
    // `linear_cpu`).
    let mut documented: Vec<(&str, u64)> = DOWNLEVEL_MISFITS
        .iter()
        .copied()
        .filter(|(name, _)| {
            let fam = tgraph::internals::family(name).unwrap_or_else(|| panic!("no family {name}"));
            e.features().contains(fam.requires)
        })
        .collect();
    documented.sort();
    assert_eq!(misfits, documented, "the kernels that do not fit downlevel_defaults");
}

#[test]
fn a_step_on_downlevel_limits_fails_with_the_limit_and_changes_nothing() {
    let e = engine_with(LimitsRequest::Explicit(Box::new(wgpu::Limits::downlevel_defaults())));
    let mut cfg = HeadConfig::new(8, 16, 8, Repr::PairT);
    cfg.seed = 3;
    let mut head = TGraphHead::new(&e, cfg).unwrap();
    let before = head.params().flat_values().unwrap();
    let layout = BatchLayout::uniform(2, 3).unwrap();
    let mut r = rng(1);
    let (features, _) = rand_vec(&mut r, 6 * 8);
    let rows = head.num_rows(&layout);
    let (targets, _) = rand_vec(&mut r, rows * 3);
    let mask = vec![1.0f32; rows];
    let err = head
        .step(&layout, Features::Host(&features), &targets, &mask, &StepOptions::default())
        .expect_err("a step needing 8 storage buffers per stage ran on a device allowing 4");
    let msg = err.to_string();
    assert!(
        matches!(err, Error::KernelLimit { .. }) && msg.contains("max_storage_buffers_per_shader_stage"),
        "{msg}"
    );
    assert_eq!(head.params().flat_values().unwrap(), before, "the refused step changed the parameters");
}

#[test]
fn variables_map_to_engine_and_head_options_and_bad_values_name_the_variable() {
    use tgraph::gpu::{AdapterChoice, KernelTier, Kernels, LinearPath};
    use tgraph::HeadOptions;
    let vars = |pairs: &'static [(&'static str, &'static str)]| {
        move |k: &str| pairs.iter().find(|(n, _)| *n == k).map(|(_, v)| v.to_string())
    };
    let all = vars(&[
        ("TGRAPH_KERNELS", "portable"),
        ("TGRAPH_LINEAR", "cpu-nosg"),
        ("TGRAPH_KERNEL_TIER", "quick"),
        ("TGRAPH_FUSED", "0"),
        ("WGPU_ADAPTER_NAME", "llvm"),
    ]);
    let o = EngineOptions::default().with_vars(all).unwrap();
    assert_eq!(o.kernels, Kernels::Portable);
    assert_eq!(o.linear, Some(LinearPath::CpuNoSubgroup));
    assert_eq!(o.tier, Some(KernelTier::Quick));
    // The adapter variable is read only where a caller asks for it.
    assert_eq!(o.adapter, AdapterChoice::Best);
    assert_eq!(AdapterChoice::from_vars(all), AdapterChoice::Named("llvm".into()));
    assert_eq!(AdapterChoice::from_vars(vars(&[("WGPU_ADAPTER_NAME", " ")])), AdapterChoice::Best);
    assert_eq!(AdapterChoice::default(), AdapterChoice::Best);
    let h = HeadOptions::default().with_vars(all).unwrap();
    assert_eq!(h, HeadOptions { fused: false, fused_decode: true });
    let o = EngineOptions::default().with_vars(vars(&[("TGRAPH_KERNELS", "")])).unwrap();
    assert_eq!((o.kernels, o.linear, o.tier), (Kernels::Auto, None, None));
    assert_eq!(
        HeadOptions::default().with_vars(vars(&[("TGRAPH_FUSED", "")])).unwrap(),
        HeadOptions::default()
    );
    for (var, bad) in [("TGRAPH_KERNELS", "gpu"), ("TGRAPH_LINEAR", "fast"), ("TGRAPH_KERNEL_TIER", "slow")] {
        let err = EngineOptions::default()
            .with_vars(|k| (k == var).then(|| bad.to_string()))
            .expect_err(&format!("{var}={bad} was accepted"));
        let msg = err.to_string();
        assert!(msg.contains(var) && msg.contains(bad), "{msg}");
    }
    let err = HeadOptions::default()
        .with_vars(|k| (k == "TGRAPH_FUSED").then(|| "yes".to_string()))
        .expect_err("TGRAPH_FUSED=yes was accepted");
    assert!(err.to_string().contains("TGRAPH_FUSED") && err.to_string().contains("yes"), "{err}");
}

#[test]
fn the_kernel_switch_picks_the_dense_layer_path() {
    use tgraph::gpu::{Kernels, LinearPath};
    quiet_display_probe();
    let open = |kernels| {
        Engine::with_options(EngineOptions { kernels, ..Default::default() }).unwrap().linear_path()
    };
    assert_eq!(open(Kernels::Portable), LinearPath::Portable);
    let cpu = open(Kernels::Cpu);
    assert!(matches!(cpu, LinearPath::CpuSubgroup | LinearPath::CpuNoSubgroup), "{cpu:?}");
    let auto = open(Kernels::Auto);
    let is_cpu = engine().adapter().device_type == "Cpu";
    assert_eq!(auto, if is_cpu { cpu } else { LinearPath::Portable });
}
