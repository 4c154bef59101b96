// decode_loss_common.wgsl (prepended) with scalar elements: any k, any W offset and stride.
// decode_predict runs the forward alone.

@group(0) @binding(3) var<storage, read> h: array<f32>;
@group(0) @binding(4) var<storage, read> w: array<f32>;
@group(0) @binding(7) var<storage, read_write> dh: array<f32>;
@group(0) @binding(8) var<storage, read_write> part: array<f32>;

// The prelude's leaky ReLU. With `activated`, h was written by a fused activation epilogue:
// used as it is (lrelu' in dH is read from its sign, which the activation keeps).
fn act(v: f32) -> f32 {
    if (p.activated != 0u) { return v; }
    return lrelu(v, p.slope);
}

fn w_at(e: u32) -> f32 { return w[e]; }

fn loss_partial(g: u32) -> f32 { return part[4u + g * p.stride + 3u * p.k + 3u]; }

fn set_total(l: f32) { part[0] = l; }

// Partial dot products of lane lid's columns k ≡ lid (mod WG) for rows r0..r0+R, into red.
fn partial_dots(r0: u32, lid: u32) {
    var acc: array<f32, 48>;
    for (var i = 0u; i < 48u; i++) { acc[i] = 0.0; }
    for (var k = lid; k < p.k; k += WG) {
        let w0 = w[p.w_off + k];
        let w1 = w[p.w_off + p.w_ld + k];
        let w2 = w[p.w_off + 2u * p.w_ld + k];
        // A constant trip count (the rows past the end repeat the last row, unused) keeps
        // acc in registers.
        for (var r = 0u; r < R; r++) {
            let a = act(h[min(r0 + r, p.rows - 1u) * p.k + k]);
            acc[3u * r] += a * w0;
            acc[3u * r + 1u] += a * w1;
            acc[3u * r + 2u] += a * w2;
        }
    }
    for (var i = 0u; i < 48u; i++) { red[i * WG + lid] = acc[i]; }
}

@compute @workgroup_size(64)
fn decode_loss(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let g = wg.y * nwg.x + wg.x;
    if (g >= p.groups) { return; }  // uniform per workgroup: no barrier is skipped by a part
    let r0 = g * R;
    let nr = min(R, p.rows - r0);
    // 1. The decode's dot products.
    partial_dots(r0, lid);
    workgroupBarrier();
    // 2. One lane per row: the output, its loss and dY (lanes summed in order).
    loss_rows(r0, nr, lid);
    workgroupBarrier();
    // 3. dH of this lane's columns, and their dW partials (rows summed in order).
    let base = 4u + g * p.stride;
    for (var k = lid; k < p.k; k += WG) {
        let w0 = w[p.w_off + k];
        let w1 = w[p.w_off + p.w_ld + k];
        let w2 = w[p.w_off + 2u * p.w_ld + k];
        var g0 = 0.0;
        var g1 = 0.0;
        var g2 = 0.0;
        for (var r = 0u; r < R; r++) {
            let e = min(r0 + r, p.rows - 1u) * p.k + k;
            let v = h[e];
            let a = act(v);
            let d0 = dys[3u * r];
            let d1 = dys[3u * r + 1u];
            let d2 = dys[3u * r + 2u];
            let gy = d0 * w0 + d1 * w1 + d2 * w2;
            if (r < nr) { dh[e] = gy * dlrelu(v, p.slope); }
            g0 += d0 * a;
            g1 += d1 * a;
            g2 += d2 * a;
        }
        part[base + k] = g0;
        part[base + p.k + k] = g1;
        part[base + 2u * p.k + k] = g2;
    }
    if (lid == 0u) {
        let bl = bias_and_loss(nr);
        for (var c = 0u; c < 4u; c++) { part[base + 3u * p.k + c] = bl[c]; }
    }
}

// The forward alone, for prediction: dh[3·row + c] = y[row, c] including the z offset, the
// same float operations as decode_loss's outputs.
@compute @workgroup_size(64)
fn decode_predict(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_index) lid: u32) {
    let g = wg.y * nwg.x + wg.x;
    if (g >= p.groups) { return; }
    let r0 = g * R;
    let nr = min(R, p.rows - r0);
    partial_dots(r0, lid);
    workgroupBarrier();
    if (lid < nr) {
        for (var c = 0u; c < 3u; c++) { dh[3u * (r0 + lid) + c] = output(lid, c); }
    }
}
