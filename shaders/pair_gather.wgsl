// pair_gather_common.wgsl (prepended) with scalar elements: any width, any offsets.

@group(0) @binding(2) var<storage, read> src: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

fn ld_src(e: u32, n: u32) -> vec4<f32> {
    var v = vec4<f32>(0.0);
    for (var q = 0u; q < n; q++) { v[q] = src[e + q]; }
    return v;
}

fn ld_bias(e: u32, n: u32) -> vec4<f32> {
    var v = vec4<f32>(0.0);
    for (var q = 0u; q < n; q++) { v[q] = bias[e + q]; }
    return v;
}

fn st_out(e: u32, n: u32, v: vec4<f32>) {
    for (var q = 0u; q < n; q++) { out[e + q] = v[q]; }
}

// Naive pair rows: out[r] = [src[a] ; src[b]], out_cols = 2·width.
@compute @workgroup_size(64, 4)
fn gather(@builtin(global_invocation_id) gid: vec3<u32>) {
    let r = gid.y;
    if (4u * gid.x >= p.out_cols || r >= p.rows) { return; }
    let ab = row_cameras(r);
    for (var q = 0u; q < 4u; q++) {
        let col = 4u * gid.x + q;
        if (col < p.out_cols) {
            var v: f32;
            if (col < p.width) {
                v = src[ab.x * p.src_rs + col];
            } else {
                v = src[ab.y * p.src_rs + col - p.width];
            }
            out[r * p.out_cols + col] = v;
        }
    }
}

