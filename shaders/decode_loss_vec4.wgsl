// decode_loss_common.wgsl (prepended) with vec4 elements of h, W, dH and the partials, for k,
// W's offset and row stride multiples of 4 (so the partials' blocks are vec4-aligned too).
// Lane q of a row group loads the vec4 of columns 4q..4q+3 (+ 64t): its four components are
// the scalar module's lanes 4q..4q+3, summed in the same order.

@group(0) @binding(3) var<storage, read> h: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> w: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> dh: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read_write> part: array<vec4<f32>>;

fn act(v: vec4<f32>) -> vec4<f32> {
    if (p.activated != 0u) { return v; }
    return lrelu4(v, p.slope);
}

fn w_at(e: u32) -> f32 { return w[e >> 2u][e & 3u]; }

fn loss_partial(g: u32) -> f32 { return part[(4u + g * p.stride + 3u * p.k) >> 2u].w; }

fn set_total(l: f32) { part[0] = vec4<f32>(l, 0.0, 0.0, 0.0); }

// 16 lanes per row group, 4 row groups of 4 rows: lane (q, rg) holds the partial dot
// products of rows r0 + 4rg .. + 3 over the columns 4q + c + 64t, for the 3 outputs.
fn partial_dots(r0: u32, lid: u32) {
    let q = lid % 16u;
    let rg = lid / 16u;
    let kv = p.k >> 2u;
    let wo = p.w_off >> 2u;
    let wl = p.w_ld >> 2u;
    let last = p.rows - 1u;
    let h0 = min(r0 + 4u * rg, last) * kv;
    let h1 = min(r0 + 4u * rg + 1u, last) * kv;
    let h2 = min(r0 + 4u * rg + 2u, last) * kv;
    let h3 = min(r0 + 4u * rg + 3u, last) * kv;
    var a00 = vec4<f32>(0.0); var a01 = vec4<f32>(0.0); var a02 = vec4<f32>(0.0);
    var a10 = vec4<f32>(0.0); var a11 = vec4<f32>(0.0); var a12 = vec4<f32>(0.0);
    var a20 = vec4<f32>(0.0); var a21 = vec4<f32>(0.0); var a22 = vec4<f32>(0.0);
    var a30 = vec4<f32>(0.0); var a31 = vec4<f32>(0.0); var a32 = vec4<f32>(0.0);
    for (var j = q; j < kv; j += 16u) {
        let w0 = w[wo + j];
        let w1 = w[wo + wl + j];
        let w2 = w[wo + 2u * wl + j];
        let x0 = act(h[h0 + j]);
        let x1 = act(h[h1 + j]);
        let x2 = act(h[h2 + j]);
        let x3 = act(h[h3 + j]);
        a00 += x0 * w0; a01 += x0 * w1; a02 += x0 * w2;
        a10 += x1 * w0; a11 += x1 * w1; a12 += x1 * w2;
        a20 += x2 * w0; a21 += x2 * w1; a22 += x2 * w2;
        a30 += x3 * w0; a31 += x3 * w1; a32 += x3 * w2;
    }
    let rr = 4u * rg;
    let accs = array<vec4<f32>, 12>(a00, a01, a02, a10, a11, a12, a20, a21, a22, a30, a31, a32);
    for (var i = 0u; i < 12u; i++) {
        // Row rr + i/3, output i%3: red[(3·row + c)·WG + lane] for the scalar lanes 4q..4q+3.
        let o = (3u * rr + i) * WG + 4u * q;
        let v = accs[i];
        red[o] = v.x;
        red[o + 1u] = v.y;
        red[o + 2u] = v.z;
        red[o + 3u] = v.w;
    }
}

@compute @workgroup_size(64)
fn decode_loss(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let g = wg.y * nwg.x + wg.x;
    if (g >= p.groups) { return; }  // uniform per workgroup: no barrier is skipped by a part
    let r0 = g * R;
    let nr = min(R, p.rows - r0);
    partial_dots(r0, lid);
    workgroupBarrier();
    loss_rows(r0, nr, lid);
    workgroupBarrier();
    // dH of this lane's vec4 columns, and their dW partials (rows summed in order).
    let kv = p.k >> 2u;
    let wo = p.w_off >> 2u;
    let wl = p.w_ld >> 2u;
    let base = (4u + g * p.stride) >> 2u;
    for (var j = lid; j < kv; j += WG) {
        let w0 = w[wo + j];
        let w1 = w[wo + wl + j];
        let w2 = w[wo + 2u * wl + j];
        var g0 = vec4<f32>(0.0);
        var g1 = vec4<f32>(0.0);
        var g2 = vec4<f32>(0.0);
        for (var r = 0u; r < R; r++) {
            let e = min(r0 + r, p.rows - 1u) * kv + j;
            let v = h[e];
            let a = act(v);
            let d0 = dys[3u * r];
            let d1 = dys[3u * r + 1u];
            let d2 = dys[3u * r + 2u];
            let gy = d0 * w0 + d1 * w1 + d2 * w2;
            if (r < nr) { dh[e] = gy * dlrelu4(v, p.slope); }
            g0 += d0 * a;
            g1 += d1 * a;
            g2 += d2 * a;
        }
        part[base + j] = g0;
        part[base + kv + j] = g1;
        part[base + 2u * kv + j] = g2;
    }
    if (lid == 0u) { part[base + 3u * kv] = bias_and_loss(nr); }
}
