// The head's last layer and its loss in one pass over the rows (docs/spec.md §3–4):
//   a = lrelu(h),  y = a Wᵀ + b (+ e3 for pair-t),  loss = Σ_rows scale_s · mask · Σ |y − t|,
//   dY = grad_weight · scale_s · mask · sign(y − t),  dH = (dY W) ⊙ lrelu'(h),
// with per-workgroup partials of dW = dYᵀ a, db = Σ dY and of the loss, each summed in a fixed
// order (no atomics), so results are bitwise reproducible. W is [3, k] with row stride w_ld at
// w_off of the parameter buffer, b at b_off. A dispatch may cover a chunk of rows: local row r
// is global row row_start + r; row offsets are offs[row_base + s], s = 0..=B; scale[s]
// multiplies sequence s. Workgroup g covers rows 16g..16g+15 and writes its block of part at
// 4 + g·stride: [dW row 0 (k) | dW row 1 (k) | dW row 2 (k) | db (3) | loss (1)]; part[0]
// receives the total loss (part[1..4] pad it to a vec4). decode_predict runs the forward alone.

struct DecodeLoss {
    rows: u32, k: u32, b: u32, row_base: u32,
    row_start: u32, w_off: u32, w_ld: u32, b_off: u32,
    slope: f32, z_offset: f32, grad_weight: f32, stride: u32,  // stride = 3k + 4
    groups: u32, activated: u32, _p1: u32, _p2: u32,  // activated: h is lrelu(·) already
}

@group(0) @binding(0) var<uniform> p: DecodeLoss;
@group(0) @binding(1) var<storage, read> offs: array<u32>;
@group(0) @binding(2) var<storage, read> scale: array<f32>;
@group(0) @binding(3) var<storage, read> h: array<f32>;
@group(0) @binding(4) var<storage, read> w: array<f32>;
@group(0) @binding(5) var<storage, read> tgt: array<f32>;
@group(0) @binding(6) var<storage, read> mask: array<f32>;
@group(0) @binding(7) var<storage, read_write> dh: array<f32>;
@group(0) @binding(8) var<storage, read_write> part: array<f32>;

const WG: u32 = 64u;
const R: u32 = 16u;

fn find_seq(r: u32) -> u32 {
    var lo = 0u;
    var hi = p.b;
    while (hi - lo > 1u) {
        let mid = (lo + hi) / 2u;
        if (offs[p.row_base + mid] <= r) { lo = mid; } else { hi = mid; }
    }
    return lo;
}

// PyTorch's LeakyReLU: h = 0 takes the slope branch.
// With `activated`, h was written by a fused activation epilogue: used as it is (lrelu' in dH
// is read from its sign, which the activation keeps).
fn act(v: f32) -> f32 { return select(select(p.slope * v, v, v > 0.0), v, p.activated != 0u); }

var<workgroup> red: array<f32, 3072>;  // [3R outputs][WG lanes]
var<workgroup> dys: array<f32, 48>;    // dY of the workgroup's rows, [R, 3]
var<workgroup> lossr: array<f32, 16>;  // per-row loss

// Partial dot products of lane lid's columns k ≡ lid (mod WG) for rows r0..r0+nr, into red.
fn partial_dots(r0: u32, nr: u32, lid: u32) {
    var acc: array<f32, 48>;
    for (var i = 0u; i < 48u; i++) { acc[i] = 0.0; }
    for (var k = lid; k < p.k; k += WG) {
        let w0 = w[p.w_off + k];
        let w1 = w[p.w_off + p.w_ld + k];
        let w2 = w[p.w_off + 2u * p.w_ld + k];
        // A constant trip count (the rows past nr repeat the last row, unused) keeps acc in
        // registers.
        for (var r = 0u; r < R; r++) {
            let a = act(h[min(r0 + r, p.rows - 1u) * p.k + k]);
            acc[3u * r] += a * w0;
            acc[3u * r + 1u] += a * w1;
            acc[3u * r + 2u] += a * w2;
        }
    }
    for (var i = 0u; i < 48u; i++) { red[i * WG + lid] = acc[i]; }
}

// Output c of the workgroup's row i (after partial_dots and a barrier): lanes summed in
// order, then b, then the z offset.
fn output(i: u32, c: u32) -> f32 {
    var y = 0.0;
    for (var j = 0u; j < WG; j++) { y += red[(3u * i + c) * WG + j]; }
    y += w[p.b_off + c];
    if (c == 2u) { y += p.z_offset; }
    return y;
}

@compute @workgroup_size(64)
fn decode_loss(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let g = wg.y * nwg.x + wg.x;
    if (g >= p.groups) { return; }  // uniform per workgroup: no barrier is skipped by a part
    let r0 = g * R;
    let nr = min(R, p.rows - r0);
    // 1. The decode's dot products.
    partial_dots(r0, nr, lid);
    workgroupBarrier();
    // 2. One lane per row: the output, its loss and dY (lanes summed in order).
    if (lid < nr) {
        let row = r0 + lid;
        let s = scale[find_seq(p.row_start + row)];
        let m = mask[row];
        var l = 0.0;
        for (var c = 0u; c < 3u; c++) {
            let d = output(lid, c) - tgt[3u * row + c];
            l += abs(d);
            dys[3u * lid + c] = p.grad_weight * s * m * sign(d);
        }
        lossr[lid] = s * m * l;
    } else if (lid < R) {
        // Rows past the end take no part in the dW partials below.
        for (var c = 0u; c < 3u; c++) { dys[3u * lid + c] = 0.0; }
    }
    workgroupBarrier();
    // 3. dH of this lane's columns, and their dW partials.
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
            if (r < nr) { dh[e] = select(p.slope * gy, gy, v > 0.0); }
            g0 += d0 * a;
            g1 += d1 * a;
            g2 += d2 * a;
        }
        part[base + k] = g0;
        part[base + p.k + k] = g1;
        part[base + 2u * p.k + k] = g2;
    }
    if (lid == 0u) {
        var l = 0.0;
        var b0 = 0.0;
        var b1 = 0.0;
        var b2 = 0.0;
        for (var r = 0u; r < nr; r++) {
            l += lossr[r];
            b0 += dys[3u * r];
            b1 += dys[3u * r + 1u];
            b2 += dys[3u * r + 2u];
        }
        part[base + 3u * p.k] = b0;
        part[base + 3u * p.k + 1u] = b1;
        part[base + 3u * p.k + 2u] = b2;
        part[base + 3u * p.k + 3u] = l;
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
    partial_dots(r0, nr, lid);
    workgroupBarrier();
    if (lid < nr) {
        for (var c = 0u; c < 3u; c++) { dh[3u * (r0 + lid) + c] = output(lid, c); }
    }
}

var<workgroup> tot: array<f32, 64>;

// part[0] = Σ_g loss partial of workgroup g, one workgroup, in a fixed order.
@compute @workgroup_size(64)
fn decode_loss_total(@builtin(local_invocation_index) lid: u32) {
    var acc = 0.0;
    for (var g = lid; g < p.groups; g += WG) { acc += part[4u + g * p.stride + 3u * p.k + 3u]; }
    tot[lid] = acc;
    workgroupBarrier();
    for (var s = 32u; s > 0u; s /= 2u) {
        if (lid < s) { tot[lid] += tot[lid + s]; }
        workgroupBarrier();
    }
    if (lid == 0u) { part[0] = tot[0]; }
}
