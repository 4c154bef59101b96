// A and B of the dense layers as f32 arrays (after shaders/linear_common.wgsl): the strided
// kernels index them directly; the tiled kernels read them through these accessors.
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;

// The tiled kernels' global loads: one element per load.
const VEC4: bool = false;

fn a_at(i: u32) -> f32 {
    return a[i];
}

fn b_at(i: u32) -> f32 {
    return b[i];
}

// Never called in this module (VEC4 is false); declared so the tiled source compiles.
fn a4_at(i: u32) -> vec4<f32> {
    return vec4<f32>(a[i], a[i + 1u], a[i + 2u], a[i + 3u]);
}

fn b4_at(i: u32) -> vec4<f32> {
    return vec4<f32>(b[i], b[i + 1u], b[i + 2u], b[i + 3u]);
}
