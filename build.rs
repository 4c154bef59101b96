//! Generates the kernels that must be unrolled to be fast — the CPU-tuned dense layers
//! (shaders/linear_cpu.rs says why) and the peak probe (shaders/peak.rs) — into $OUT_DIR,
//! where src/gpu/kernels.rs includes them.
#[path = "shaders/linear_cpu.rs"]
mod linear_cpu;
#[path = "shaders/peak.rs"]
mod peak;

use linear_cpu::{module, Mode};

/// Reduction block lengths: a short one that compiles in about a second, a long one that
/// runs faster and compiles in the background.
pub const BLOCKS: [usize; 2] = [32, 128];

fn main() {
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    for (name, mode) in [("linear_cpu.wgsl", Mode::Subgroup), ("linear_cpu_nosg.wgsl", Mode::NoSubgroup)] {
        std::fs::write(out.join(name), module(mode, &BLOCKS)).expect("writing a generated shader");
    }
    std::fs::write(out.join("peak.wgsl"), peak::module()).expect("writing a generated shader");
    println!("cargo:rerun-if-changed=shaders/linear_cpu.rs");
    println!("cargo:rerun-if-changed=shaders/peak.rs");
    println!("cargo:rerun-if-changed=build.rs");
}
