// A and B of the tiled dense layers as vec4 arrays (after shaders/linear_common.wgsl), for
// views whose offsets, strides and contiguous extents are multiples of 4 and whose bindings
// are whole vec4s (src/ops/linear.rs checks both): the tile copies load one vec4 (4
// consecutive elements of the contiguous dimension) per load.
@group(0) @binding(1) var<storage, read> a: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> b: array<vec4<f32>>;

const VEC4: bool = true;

fn a_at(i: u32) -> f32 {
    return a[i >> 2u][i & 3u];
}

fn b_at(i: u32) -> f32 {
    return b[i >> 2u][i & 3u];
}

// The vec4 at element i (a multiple of 4).
fn a4_at(i: u32) -> vec4<f32> {
    return a[i >> 2u];
}

fn b4_at(i: u32) -> vec4<f32> {
    return b[i >> 2u];
}
