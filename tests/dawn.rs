//! Every kernel on Dawn, the WebGPU implementation of Chrome (its WGSL compiler is Tint),
//! through the npm `webgpu` package: every entry point of every family in
//! `tgraph::internals::FAMILIES`, with the override constants the engine builds it with
//! (`Kernel::constants`), from the WGSL a WebGPU implementation is handed
//! (`Family::webgpu_source`), is parsed, validated and compiled into a compute pipeline by
//! `web/tests/dawn-compile.mjs`, with layout 'auto' and with the family's own bind group layout.
//! Nothing is run. See docs/guarantees.md.
//!
//! The Dawn check is ignored by default; `scripts/check-dawn.sh` runs it, as
//! `cargo test --test dawn -- --ignored`, after `npm ci --prefix web` and with a Mesa ≥ 24
//! lavapipe (`scripts/install-lavapipe.sh --print-icd`; Dawn refuses Debian 12's Mesa 22.3). It fails, never
//! skips, when node or the npm package is missing. The other test here needs neither.
//! `TGRAPH_DAWN_KERNELS=PATH` keeps the list of kernels the script is given at PATH.
use naga::valid::{Capabilities, ValidationFlags, Validator};
use serde_json::{json, Value};
use std::path::Path;
use std::process::Command;
use tgraph::internals::{Bind, Family, Kernel, FAMILIES};

/// The `enable` directives a WebGPU source starts with, in order.
fn directives(source: &str) -> Vec<String> {
    source
        .lines()
        .map_while(|l| l.strip_prefix("enable "))
        .map(|rest| rest.trim_end_matches(';').trim().to_string())
        .collect()
}

#[test]
fn webgpu_sources_enable_exactly_what_their_families_require() {
    let mut with_directive = 0;
    for fam in FAMILIES {
        let web = fam.webgpu_source();
        let mut expected = Vec::new();
        if fam.requires.contains(wgpu::Features::SHADER_F16) {
            expected.push("f16");
        }
        if fam.requires.contains(wgpu::Features::SUBGROUP) {
            expected.push("subgroups");
        }
        assert_eq!(directives(&web), expected, "{}: the WebGPU source's enable directives", fam.name);
        with_directive += !expected.is_empty() as usize;
        // The rest is the source itself, which naga (wgpu's native path) still parses.
        assert!(
            web.ends_with(fam.source),
            "{}: the WebGPU source is not the source with directives",
            fam.name
        );
        naga::front::wgsl::parse_str(fam.source)
            .unwrap_or_else(|e| panic!("{}: naga: {}", fam.name, e.emit_to_string(fam.source)));
    }
    // The CPU-tuned dense layers use subgroups: the check above is not vacuous.
    assert!(with_directive >= 1, "no family needs a directive");
    assert!(tgraph::internals::family("linear_cpu")
        .unwrap()
        .webgpu_source()
        .starts_with("enable subgroups;\n"));
}

fn bind_name(b: Bind) -> &'static str {
    match b {
        Bind::Uniform => "uniform",
        Bind::Read => "read",
        Bind::ReadWrite => "read_write",
    }
}

/// Whether a pipeline constant's key names the override (by its name or its `@id`, as in
/// WebGPU and wgpu).
fn names(key: &str, o: &naga::Override) -> bool {
    Some(key) == o.name.as_deref() || o.id.is_some_and(|id| key == id.to_string())
}

/// The JSON `web/tests/dawn-compile.mjs` reads for one family; the number of kernels in it.
fn family_json(fam: &'static Family) -> Result<(Value, usize), String> {
    let module = naga::front::wgsl::parse_str(fam.source)
        .map_err(|e| format!("{}: {}", fam.name, e.emit_to_string(fam.source)))?;
    let info = Validator::new(ValidationFlags::all(), Capabilities::all())
        .validate(&module)
        .map_err(|e| format!("{}: {}", fam.name, e.emit_to_string(fam.source)))?;
    let needs = fam.needs()?;
    // WebGPU's names of the features (`Features::as_str`); a native-only one has a `wgpu-`
    // name no WebGPU adapter offers, and its kernels fail as not compiled.
    let features: Vec<&str> =
        fam.requires.iter().map(|f| f.as_str().unwrap_or("(unnamed wgpu feature)")).collect();
    let overrides: Vec<Value> = module
        .overrides
        .iter()
        .map(|(_, o)| json!({ "name": o.name, "id": o.id, "has_default": o.init.is_some() }))
        .collect();
    let mut entries = Vec::new();
    for (i, ep) in module.entry_points.iter().enumerate() {
        let entry: &'static str = Box::leak(ep.name.clone().into_boxed_str());
        let kernel = Kernel::new(fam, entry);
        let constants = kernel.constants();
        // As the engine builds it: every override without a default gets a constant, and
        // every constant names an override.
        for (_, o) in module.overrides.iter() {
            if o.init.is_none() && !constants.iter().any(|(k, _)| names(k, o)) {
                return Err(format!(
                    "{}: override {:?} has no default and no constant",
                    kernel.label(),
                    o.name
                ));
            }
        }
        for (k, _) in constants {
            if !module.overrides.iter().any(|(_, o)| names(k, o)) {
                return Err(format!("{}: constant {k} names no override", kernel.label()));
            }
        }
        let uses = info.get_entry_point(i);
        let mut bindings: Vec<u32> = module
            .global_variables
            .iter()
            .filter(|(h, _)| !uses[*h].is_empty())
            .filter_map(|(_, g)| g.binding.as_ref())
            .map(|rb| {
                if rb.group != 0 || rb.binding as usize >= fam.layout.len() {
                    Err(format!("{}: binding {:?} is not in the family's layout", kernel.label(), rb))
                } else {
                    Ok(rb.binding)
                }
            })
            .collect::<Result<_, _>>()?;
        bindings.sort_unstable();
        let need = needs
            .iter()
            .find(|(n, _)| n == entry)
            .map(|(_, n)| n)
            .ok_or_else(|| format!("{}: no needs reflected", kernel.label()))?;
        entries.push(json!({
            "entry": entry,
            "constants": constants.iter().map(|(k, v)| (k.to_string(), json!(v))).collect::<serde_json::Map<_, _>>(),
            "needs": {
                "storage_buffers": need.storage_buffers,
                "workgroup_size": need.workgroup_size,
                "workgroup_bytes": need.workgroup_bytes,
            },
            "bindings": bindings,
        }));
    }
    if entries.is_empty() {
        return Err(format!("{} has no entry point", fam.name));
    }
    let web = fam.webgpu_source();
    let prepended_lines = web[..web.len() - fam.source.len()].matches('\n').count();
    let n = entries.len();
    Ok((
        json!({
            "name": fam.name,
            "features": features,
            "webgpu_source": web,
            "prepended_lines": prepended_lines,
            "layout": fam.layout.iter().map(|b| bind_name(*b)).collect::<Vec<_>>(),
            "overrides": overrides,
            "entries": entries,
        }),
        n,
    ))
}

#[test]
#[ignore = "needs node and `npm ci --prefix web` (scripts/check-dawn.sh)"]
fn every_kernel_compiles_on_dawn() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let node_ok = Command::new("node").arg("--version").output().map(|o| o.status.success()).unwrap_or(false);
    assert!(node_ok, "node is not on PATH: install Node.js (20 or later), then `npm ci --prefix web`");
    let package = root.join("web/node_modules/webgpu/package.json");
    assert!(
        package.is_file(),
        "the npm package `webgpu` is not installed ({} is missing): run `npm ci --prefix web`",
        package.display()
    );

    let mut families = Vec::new();
    let mut kernels = 0;
    for fam in FAMILIES {
        let (json, n) = family_json(fam).unwrap_or_else(|e| panic!("{e}"));
        families.push(json);
        kernels += n;
    }
    let dir = tempfile::tempdir().expect("a temporary directory");
    let list = dir.path().join("kernels.json");
    let bytes = serde_json::to_vec_pretty(&json!({ "families": families })).unwrap();
    std::fs::write(&list, &bytes).unwrap();
    // TGRAPH_DAWN_KERNELS=PATH keeps a copy, for `node web/tests/dawn-compile.mjs PATH` by hand.
    if let Some(keep) = std::env::var_os("TGRAPH_DAWN_KERNELS") {
        std::fs::write(&keep, &bytes)
            .unwrap_or_else(|e| panic!("writing {}: {e}", Path::new(&keep).display()));
    }

    let run = Command::new("node")
        .arg(root.join("web/tests/dawn-compile.mjs"))
        .arg(&list)
        .current_dir(root)
        .output()
        .expect("running node");
    let stdout = String::from_utf8_lossy(&run.stdout);
    let stderr = String::from_utf8_lossy(&run.stderr);
    eprintln!("{stdout}");
    let report = || {
        let interesting: Vec<&str> = stdout.lines().filter(|l| !l.starts_with("ok ")).collect();
        format!("{}\n{}", interesting.join("\n"), stderr.trim())
    };
    assert!(run.status.success(), "Dawn did not compile every kernel ({}):\n{}", run.status, report());
    // The script saw every kernel: the summary counts them all as passed.
    let summary = stdout.lines().rev().find(|l| l.ends_with(" failed")).unwrap_or("");
    assert_eq!(summary, format!("{kernels} passed, 0 failed"), "the summary line:\n{}", report());
}
