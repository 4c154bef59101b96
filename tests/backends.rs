//! Every backend, without the hardware: every entry point of every WGSL module the engine can
//! hand to wgpu (`ops::FAMILIES`: the portable, CPU-tuned and no-subgroup dense layers, the
//! scalar and vec4 modules, every tier's entry points), with the override constants the
//! engine builds it with (`Kernel::constants`), translated by naga to SPIR-V, MSL, HLSL and
//! GLSL the way wgpu does when it creates the pipeline: overrides resolved per entry point,
//! one entry point per output, binding maps from the family's layout. The SPIR-V is checked
//! by `spirv-val`, the GLSL by `glslangValidator` (Debian's spirv-tools and glslang-tools);
//! MSL and HLSL are translated only. A failure names the kernel (entry point), the variant
//! (module and constants) and the backend. See docs/guarantees.md.
use naga::back;
use naga::back::glsl::Version;
use naga::back::hlsl::ShaderModel;
use naga::valid::{ModuleInfo, ValidationFlags};
use naga::{Module, ResourceBinding, ShaderStage};
use std::path::Path;
use std::process::Command;
use tgraph::internals::FAMILIES;
use tgraph::internals::{Bind, Family, Kernel};

/// A target language and version, as one of wgpu's backends would ask naga for it.
#[derive(Clone, Copy, Debug)]
enum Lang {
    /// SPIR-V of this version, validated by `spirv-val --target-env ENV`: wgpu writes 1.3
    /// for a Vulkan 1.1 device (the first with subgroups), 1.6 for Vulkan 1.3 and later.
    Spv {
        version: (u8, u8),
        env: &'static str,
    },
    Msl((u8, u8)),
    Hlsl(ShaderModel),
    /// Validated by `glslangValidator`.
    Glsl(Version),
}

/// Every backend each variant is translated to, by the name failures give.
const BACKENDS: &[(&str, Lang)] = &[
    ("spir-v 1.3 (vulkan1.1)", Lang::Spv { version: (1, 3), env: "vulkan1.1" }),
    ("spir-v 1.6 (vulkan1.3)", Lang::Spv { version: (1, 6), env: "vulkan1.3" }),
    ("msl 2.1", Lang::Msl((2, 1))),
    ("hlsl sm 5.1", Lang::Hlsl(ShaderModel::V5_1)),
    ("hlsl sm 6.0", Lang::Hlsl(ShaderModel::V6_0)),
    // wgpu's GL backend: GLES 3.1 (the first with compute), and desktop GL 4.3.
    ("glsl 310 es", Lang::Glsl(Version::Embedded { version: 310, is_webgl: false })),
    ("glsl 430", Lang::Glsl(Version::Desktop(430))),
];

/// The (variant, kernel, backend) triples that must NOT translate, each with the reason the
/// backend gives (a substring of its error). An entry that starts to translate fails the test
/// as much as an unexpected failure, so the list cannot rot. `*` is every kernel of the
/// variant.
///
/// Empty: everything translates. The subgroup kernels (`linear_cpu`) translate to GLSL too,
/// naga requiring the `GL_KHR_shader_subgroup_*` extensions, and to HLSL below shader model
/// 6.0 (wave intrinsics no SM 5.1 compiler takes); wgpu offers `Features::SUBGROUP` neither
/// on GL nor on DX12 below SM 6.0, so the engine never builds them there.
const EXPECTED_FAILURES: &[(&str, &str, &str, &str)] = &[];

/// One pipeline the engine can build: an entry point of a family, with its constants.
struct Pipeline {
    kernel: Kernel,
    stage: ShaderStage,
    /// The variant as failures name it: the module and its override constants.
    variant: String,
    module: Module,
    info: ModuleInfo,
}

/// Every pipeline the engine can build, overrides resolved as wgpu resolves them.
fn pipelines() -> Result<Vec<Pipeline>, String> {
    let mut out = Vec::new();
    for fam in FAMILIES {
        let module = naga::front::wgsl::parse_str(fam.source)
            .map_err(|e| format!("variant {}: {}", fam.name, e.emit_to_string(fam.source)))?;
        // The capabilities a device with only the family's required features gives naga (wgpu's
        // own map): a module needing more than its family declares fails here.
        let info = wgpu_naga_bridge::create_validator(
            fam.requires,
            wgpu::DownlevelFlags::compliant(),
            ValidationFlags::all(),
        )
        .validate(&module)
        .map_err(|e| format!("variant {} (requires {:?}): {e:?}", fam.name, fam.requires))?;
        if module.entry_points.is_empty() {
            return Err(format!("variant {} has no entry point", fam.name));
        }
        for ep in &module.entry_points {
            let entry: &'static str = Box::leak(ep.name.clone().into_boxed_str());
            let kernel = Kernel::new(fam, entry);
            let constants: back::PipelineConstants =
                kernel.constants().iter().map(|&(k, v)| (k.to_string(), v)).collect();
            let variant = if constants.is_empty() {
                format!("{} (no override constants)", fam.name)
            } else {
                let mut c: Vec<String> = kernel.constants().iter().map(|(k, v)| format!("{k}={v}")).collect();
                c.sort();
                format!("{} ({})", fam.name, c.join(", "))
            };
            let (m, i) = back::pipeline_constants::process_overrides(
                &module,
                &info,
                Some((ep.stage, entry)),
                &constants,
            )
            .map_err(|e| format!("kernel {entry}, variant {variant}: overrides: {e}"))?;
            out.push(Pipeline {
                kernel,
                stage: ep.stage,
                variant,
                module: m.into_owned(),
                info: i.into_owned(),
            });
        }
    }
    Ok(out)
}

/// What a backend wrote.
enum Output {
    Spv(Vec<u32>),
    Text(String),
}

fn resource(binding: usize) -> ResourceBinding {
    ResourceBinding { group: 0, binding: binding as u32 }
}

/// Translates one pipeline as wgpu's backend would (its options, minus what only draws use).
fn translate(p: &Pipeline, lang: Lang) -> Result<Output, String> {
    let fam: &Family = p.kernel.family;
    let entry = p.kernel.entry.to_string();
    let (m, info) = (&p.module, &p.info);
    let restrict = naga::proc::BoundsCheckPolicies {
        index: naga::proc::BoundsCheckPolicy::Restrict,
        buffer: naga::proc::BoundsCheckPolicy::Restrict,
        image_load: naga::proc::BoundsCheckPolicy::Restrict,
        binding_array: naga::proc::BoundsCheckPolicy::Unchecked,
    };
    match lang {
        Lang::Spv { version, .. } => {
            let binding_map = (0..fam.layout.len())
                .map(|k| {
                    let info = back::spv::BindingInfo {
                        descriptor_set: 0,
                        binding: k as u32,
                        binding_array_size: None,
                    };
                    (resource(k), info)
                })
                .collect();
            let options = back::spv::Options {
                lang_version: version,
                fake_missing_bindings: false,
                binding_map,
                bounds_check_policies: restrict,
                zero_initialize_workgroup_memory: if version >= (1, 6) {
                    back::spv::ZeroInitializeWorkgroupMemoryMode::Native
                } else {
                    back::spv::ZeroInitializeWorkgroupMemoryMode::Polyfill
                },
                ..Default::default()
            };
            let pipeline = back::spv::PipelineOptions { shader_stage: p.stage, entry_point: entry };
            back::spv::write_vec(m, info, &options, Some(&pipeline))
                .map(Output::Spv)
                .map_err(|e| e.to_string())
        }
        Lang::Msl(version) => {
            let resources = (0..fam.layout.len())
                .map(|k| {
                    let target = back::msl::BindTarget {
                        buffer: Some(k as u8),
                        mutable: fam.layout[k] == Bind::ReadWrite,
                        ..Default::default()
                    };
                    (resource(k), target)
                })
                .collect();
            let ep = back::msl::EntryPointResources {
                resources,
                immediates_buffer: None,
                sizes_buffer: Some(fam.layout.len() as u8),
            };
            let options = back::msl::Options {
                lang_version: version,
                per_entry_point_map: [(entry.clone(), ep)].into_iter().collect(),
                fake_missing_bindings: false,
                bounds_check_policies: restrict,
                ..Default::default()
            };
            let pipeline =
                back::msl::PipelineOptions { entry_point: Some((p.stage, entry)), ..Default::default() };
            back::msl::write_string(m, info, &options, &pipeline)
                .map(|(s, _)| Output::Text(s))
                .map_err(|e| e.to_string())
        }
        Lang::Hlsl(shader_model) => {
            // One register space per bind group; constant buffers (b#), read-only storage
            // (t#) and read-write storage (u#) are separate register files, as in wgpu's
            // root signature.
            let mut registers = [0u32; 3];
            let binding_map = fam
                .layout
                .iter()
                .enumerate()
                .map(|(k, b)| {
                    let file = &mut registers[*b as usize];
                    *file += 1;
                    let target = back::hlsl::BindTarget {
                        space: 0,
                        register: *file - 1,
                        binding_array_size: None,
                        dynamic_storage_buffer_offsets_index: None,
                        restrict_indexing: true,
                    };
                    (resource(k), target)
                })
                .collect();
            let options = back::hlsl::Options {
                shader_model,
                binding_map,
                fake_missing_bindings: false,
                // wgpu binds the workgroup counts for `num_workgroups` here.
                special_constants_binding: Some(back::hlsl::BindTarget {
                    space: 0,
                    register: registers[Bind::Uniform as usize],
                    binding_array_size: None,
                    dynamic_storage_buffer_offsets_index: None,
                    restrict_indexing: false,
                }),
                ..Default::default()
            };
            let pipeline = back::hlsl::PipelineOptions { entry_point: Some((p.stage, entry)) };
            let mut s = String::new();
            back::hlsl::Writer::new(&mut s, &options, &pipeline)
                .write(m, info, None)
                .map(|_| Output::Text(s))
                .map_err(|e| e.to_string())
        }
        Lang::Glsl(version) => {
            // wgpu's GL backend numbers uniform and storage buffers separately.
            let (mut uniforms, mut storage) = (0u8, 0u8);
            let binding_map = fam
                .layout
                .iter()
                .enumerate()
                .map(|(k, b)| {
                    let slot = if *b == Bind::Uniform { &mut uniforms } else { &mut storage };
                    *slot += 1;
                    (resource(k), *slot - 1)
                })
                .collect();
            let options = back::glsl::Options {
                version,
                writer_flags: back::glsl::WriterFlags::empty(),
                binding_map,
                zero_initialize_workgroup_memory: true,
            };
            let pipeline =
                back::glsl::PipelineOptions { shader_stage: p.stage, entry_point: entry, multiview: None };
            let unchecked = naga::proc::BoundsCheckPolicies::default();
            let mut s = String::new();
            back::glsl::Writer::new(&mut s, m, info, &options, &pipeline, unchecked)
                .and_then(|mut w| w.write())
                .map(|_| Output::Text(s))
                .map_err(|e| e.to_string())
        }
    }
}

/// The validator of a language, if there is one here: its command and arguments before the
/// file, and the file's extension.
fn validator(lang: Lang) -> Option<(&'static str, Vec<&'static str>, &'static str)> {
    match lang {
        Lang::Spv { env, .. } => Some(("spirv-val", vec!["--target-env", env], "spv")),
        Lang::Glsl(_) => Some(("glslangValidator", vec!["-S", "comp"], "comp")),
        Lang::Msl(_) | Lang::Hlsl(_) => None,
    }
}

/// The validators must be there: a missing one fails the test, it does not skip it.
fn require_tools() {
    for (tool, arg) in [("spirv-val", "--version"), ("glslangValidator", "--version")] {
        let ok = Command::new(tool).arg(arg).output().map(|o| o.status.success()).unwrap_or(false);
        assert!(
            ok,
            "{tool} is not installed: install spirv-tools and glslang-tools \
             (`apt-get install spirv-tools glslang-tools`; scripts/install-lavapipe.sh does it)"
        );
    }
}

/// Runs the language's validator on `out` (written under `dir`); Err holds its report.
fn validate(dir: &Path, stem: &str, lang: Lang, out: &Output) -> Result<(), String> {
    let Some((tool, args, ext)) = validator(lang) else { return Ok(()) };
    let path = dir.join(format!("{stem}.{ext}"));
    let bytes: Vec<u8> = match out {
        Output::Spv(words) => words.iter().flat_map(|w| w.to_le_bytes()).collect(),
        Output::Text(s) => s.clone().into_bytes(),
    };
    std::fs::write(&path, bytes).map_err(|e| format!("writing {}: {e}", path.display()))?;
    let run = Command::new(tool).args(&args).arg(&path).output().map_err(|e| format!("{tool}: {e}"))?;
    if run.status.success() {
        return Ok(());
    }
    let report = format!("{}{}", String::from_utf8_lossy(&run.stdout), String::from_utf8_lossy(&run.stderr));
    Err(format!("{tool}: {}", report.trim().replace('\n', " | ")))
}

#[test]
fn every_kernel_translates_to_every_backend_and_validates() {
    require_tools();
    let pipelines = pipelines().unwrap_or_else(|e| panic!("{e}"));
    let dir = tempfile::tempdir().expect("a temporary directory");
    let mut wrong = Vec::new();
    // How many triples each expected failure names, and how many of them failed as expected.
    let mut expected_matched = vec![0usize; EXPECTED_FAILURES.len()];
    let mut expected_failed = 0;
    let (mut translated, mut validated) = (0, 0);
    for p in &pipelines {
        let (fam, entry) = (p.kernel.family.name, p.kernel.entry);
        for (k, &(backend, lang)) in BACKENDS.iter().enumerate() {
            let what = format!("kernel {entry}, variant {}, backend {backend}", p.variant);
            let result = translate(p, lang).and_then(|out| {
                validate(dir.path(), &format!("{fam}.{entry}.{k}"), lang, &out)?;
                Ok(validator(lang).is_some())
            });
            let expected = EXPECTED_FAILURES
                .iter()
                .position(|&(f, e, b, _)| f == fam && (e == "*" || e == entry) && b == backend);
            if let Some(x) = expected {
                expected_matched[x] += 1;
            }
            match (result, expected) {
                (Ok(checked), None) => {
                    translated += 1;
                    validated += checked as usize;
                }
                (Err(e), None) => wrong.push(format!("{what}: {e}")),
                (Ok(_), Some(x)) => wrong.push(format!(
                    "{what}: translates now; remove its expected failure ({:?}) from EXPECTED_FAILURES",
                    EXPECTED_FAILURES[x].3
                )),
                (Err(e), Some(x)) => {
                    expected_failed += 1;
                    if !e.contains(EXPECTED_FAILURES[x].3) {
                        wrong.push(format!(
                            "{what}: fails as expected, but for another reason than {:?}: {e}",
                            EXPECTED_FAILURES[x].3
                        ));
                    }
                }
            }
        }
    }
    for (x, &matched) in expected_matched.iter().enumerate() {
        if matched == 0 {
            wrong.push(format!(
                "EXPECTED_FAILURES[{x}] {:?} matches no kernel, variant and backend",
                EXPECTED_FAILURES[x]
            ));
        }
    }
    assert!(
        wrong.is_empty(),
        "{} of the backend translations went wrong:\n{}",
        wrong.len(),
        wrong.join("\n")
    );
    // Every family, every backend: no family slips through with nothing translated.
    for fam in FAMILIES {
        assert!(
            pipelines.iter().any(|p| p.kernel.family.name == fam.name),
            "{} was not enumerated",
            fam.name
        );
    }
    eprintln!(
        "{} kernels × {} backends: {translated} translated ({validated} validated by spirv-val/glslangValidator), {} expected failures",
        pipelines.len(),
        BACKENDS.len(),
        expected_failed
    );
}
