// pair_gather_common.wgsl (prepended) with one vec4 per quad: every width, row stride and
// offset a multiple of 4 (so n is always 4 and no quad straddles two cameras' halves).

@group(0) @binding(2) var<storage, read> src: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> out: array<vec4<f32>>;

fn ld_src(e: u32, n: u32) -> vec4<f32> { return src[e >> 2u]; }

fn ld_bias(e: u32, n: u32) -> vec4<f32> { return bias[e >> 2u]; }

fn st_out(e: u32, n: u32, v: vec4<f32>) { out[e >> 2u] = v; }

// Naive pair rows: out[r] = [src[a] ; src[b]], out_cols = 2·width.
@compute @workgroup_size(64, 4)
fn gather(@builtin(global_invocation_id) gid: vec3<u32>) {
    let r = gid.y;
    let col = 4u * gid.x;
    if (col >= p.out_cols || r >= p.rows) { return; }
    let ab = row_cameras(r);
    if (col < p.width) {
        st_out(r * p.out_cols + col, 4u, ld_src(ab.x * p.src_rs + col, 4u));
    } else {
        st_out(r * p.out_cols + col, 4u, ld_src(ab.y * p.src_rs + col - p.width, 4u));
    }
}
