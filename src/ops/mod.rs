//! One file per op family, mirroring `shaders/`: each holds its kernel family (WGSL source,
//! binding layout, params struct), the GPU dispatch of the forward and backward side by
//! side, what each dispatch can touch of its bindings, and an f64 CPU reference (`cpu`) the
//! tests check them against. A new op is one file here and one line in [`FAMILIES`].

/// The WGSL prelude (written by build.rs from shaders/prelude.rs: the dense layers' flag bits
/// and the leaky ReLU), which a family's source starts with where its kernels use either.
macro_rules! prelude {
    () => {
        include_str!(concat!(env!("OUT_DIR"), "/prelude.wgsl"))
    };
}

pub mod activation;
pub mod adamw;
pub mod attention;
pub mod decode_loss;
pub mod l1_loss;
pub mod layer_norm;
pub mod linear;
pub mod pair_embed;
pub mod pair_gather;
pub mod peak;
mod prelude;

use crate::gpu::kernels::Family;

/// Every kernel family of the engine (the tests validate, compile and check each one).
#[doc(hidden)] // reached through `internals`
pub const FAMILIES: &[Family] = &[
    linear::FAMILY,
    linear::CPU_FAMILY,
    linear::CPU_NOSG_FAMILY,
    linear::TILED_FAMILY,
    linear::TILED128_FAMILY,
    linear::TILED_VEC4_FAMILY,
    linear::TILED128_VEC4_FAMILY,
    activation::FAMILY,
    pair_gather::FAMILY,
    pair_gather::VEC4_FAMILY,
    l1_loss::FAMILY,
    decode_loss::FAMILY,
    decode_loss::VEC4_FAMILY,
    adamw::FAMILY,
    layer_norm::FAMILY,
    attention::FAMILY,
    peak::FAMILY,
];

/// The family named `name`.
#[doc(hidden)] // reached through `internals`
pub fn family(name: &str) -> Option<&'static Family> {
    FAMILIES.iter().find(|f| f.name == name)
}

/// Shapes and entry names of the generated kernels, written by build.rs from the generators.
pub(crate) mod shapes {
    include!(concat!(env!("OUT_DIR"), "/kernel_shapes.rs"));
}

/// Whether an op whose shapes `fit` its vec4 module runs that module: unless the recording
/// engine's `KernelOverrides::scalar_loads` asks for the scalar one (both give the same bits;
/// for tests that compare the modules).
pub(crate) fn vec4_loads(cmds: &crate::gpu::Commands, fit: bool) -> bool {
    fit && !cmds.engine().overrides().scalar_loads
}

/// Converts a size to the u32 the kernels index with.
pub(crate) fn u32_of(what: &str, v: usize) -> crate::Result<u32> {
    u32::try_from(v).map_err(|_| crate::Error::TooLarge {
        what: what.to_string(),
        bytes: v as u64,
        limit: u32::MAX as u64,
    })
}

/// Bytes up to and including f32 element `last` (0 when nothing is touched): the reach of
/// a binding whose largest index is `last`.
pub(crate) fn f32_reach(last: Option<u64>) -> u64 {
    last.map(|l| 4 * (l + 1)).unwrap_or(0)
}
