// The head's last layer and its loss in one pass over the rows (docs/spec.md §3–4):
//   a = lrelu(h),  y = a Wᵀ + b (+ e3 for pair-t),  loss = Σ_rows scale_s · mask · Σ |y − t|,
//   dY = grad_weight · scale_s · mask · sign(y − t),  dH = (dY W) ⊙ lrelu'(h),
// with per-workgroup partials of dW = dYᵀ a, db = Σ dY and of the loss, each summed in a fixed
// order (no atomics), so results are bitwise reproducible. W is [3, k] with row stride w_ld at
// w_off of the parameter buffer, b at b_off. A dispatch may cover a chunk of rows: local row r
// is global row row_start + r; row offsets are offs[row_base + s], s = 0..=B; scale[s]
// multiplies sequence s. Workgroup g covers rows 16g..16g+15 and writes its block of part at
// 4 + g·stride: [dW row 0 (k) | dW row 1 (k) | dW row 2 (k) | db (3) | loss (1)]; part[0]
// receives the total loss (part[1..4] pad it to a vec4).
//
// This part is shared by two modules that differ only in how h, W, dH and the partials are
// read and written: decode_loss.wgsl (scalar elements, any shape) and decode_loss_vec4.wgsl
// (vec4 elements where k, W's offset and row stride are multiples of 4: on CPU
// implementations every buffer access is a loop over the SIMD lanes, so a quarter as many
// accesses pay). Both give bitwise the same results: lane j of the 64 sums the columns
// k ≡ j (mod 64) in the same order, whichever lane of which module loads them.
// Each module defines act(·) for its element type, w_at(e) (element e of the parameter
// buffer) and loss_partial(g) (workgroup g's loss partial).

struct DecodeLoss {
    rows: u32, k: u32, b: u32, row_base: u32,
    row_start: u32, w_off: u32, w_ld: u32, b_off: u32,
    slope: f32, z_offset: f32, grad_weight: f32, stride: u32,  // stride = 3k + 4
    groups: u32, activated: u32, _p1: u32, _p2: u32,  // activated: h is lrelu(·) already
}

@group(0) @binding(0) var<uniform> p: DecodeLoss;
@group(0) @binding(1) var<storage, read> offs: array<u32>;
@group(0) @binding(2) var<storage, read> scale: array<f32>;
@group(0) @binding(5) var<storage, read> tgt: array<f32>;
@group(0) @binding(6) var<storage, read> mask: array<f32>;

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

var<workgroup> red: array<f32, 3072>;  // [3R outputs][WG lanes]
var<workgroup> dys: array<f32, 48>;    // dY of the workgroup's rows, [R, 3]
var<workgroup> lossr: array<f32, 16>;  // per-row loss

// Output c of the workgroup's row i (after the partial dot products and a barrier): lanes
// summed in order, then b, then the z offset.
fn output(i: u32, c: u32) -> f32 {
    var y = 0.0;
    for (var j = 0u; j < WG; j++) { y += red[(3u * i + c) * WG + j]; }
    y += w_at(p.b_off + c);
    if (c == 2u) { y += p.z_offset; }
    return y;
}

// One lane per row of the workgroup (rows r0..r0+nr): the output, its loss and dY, into dys
// and lossr (rows past the end get dY = 0, so they take no part in the dW partials).
fn loss_rows(r0: u32, nr: u32, lid: u32) {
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
        for (var c = 0u; c < 3u; c++) { dys[3u * lid + c] = 0.0; }
    }
}

// db and the loss of the workgroup's rows, summed in row order: [db0, db1, db2, loss].
fn bias_and_loss(nr: u32) -> vec4<f32> {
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
    return vec4<f32>(b0, b1, b2, l);
}

var<workgroup> tot: array<f32, 64>;

// part[0] = Σ_g loss partial of workgroup g, one workgroup, in a fixed order.
@compute @workgroup_size(64)
fn decode_loss_total(@builtin(local_invocation_index) lid: u32) {
    var acc = 0.0;
    for (var g = lid; g < p.groups; g += WG) { acc += loss_partial(g); }
    tot[lid] = acc;
    workgroupBarrier();
    for (var s = 32u; s > 0u; s /= 2u) {
        if (lid < s) { tot[lid] += tot[lid + s]; }
        workgroupBarrier();
    }
    if (lid == 0u) { set_total(tot[0]); }
}
