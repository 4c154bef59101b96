// Masked L1 loss of docs/spec.md §4 with per-sequence scales (k_s, the reduction, the batch size),
// reduced in a fixed order — per sequence, then over sequences — so the loss is bitwise
// reproducible. A dispatch may cover a chunk of rows: local row r is global row
// row_start + r, and pred/tgt/mask hold the chunk only. Row offsets are offs[row_base + s], s = 0..=B; scale[s] multiplies sequence s.

struct L1 {
    rows: u32, b: u32, flags: u32, z_offset: f32,  // z_offset: +1 on z for pair-t (+ e3)
    grad_weight: f32, row_base: u32, row_start: u32, _p2: u32,  // row_start: global row of local row 0
}

@group(0) @binding(0) var<uniform> p: L1;
@group(0) @binding(1) var<storage, read> offs: array<u32>;
@group(0) @binding(2) var<storage, read> pred: array<f32>;
@group(0) @binding(3) var<storage, read> tgt: array<f32>;
@group(0) @binding(4) var<storage, read> mask: array<f32>;
@group(0) @binding(5) var<storage, read> scale: array<f32>;
@group(0) @binding(6) var<storage, read_write> out: array<f32>;
@group(0) @binding(7) var<storage, read_write> aux: array<f32>;

fn row_off(s: u32) -> u32 { return offs[p.row_base + s]; }

fn find_seq(r: u32) -> u32 {
    var lo = 0u;
    var hi = p.b;
    while (hi - lo > 1u) {
        let mid = (lo + hi) / 2u;
        if (row_off(mid) <= r) { lo = mid; } else { hi = mid; }
    }
    return lo;
}

fn diff(e: u32) -> f32 {
    var z = 0.0;
    if (e % 3u == 2u) { z = p.z_offset; }
    return pred[e] + z - tgt[e];
}

// out = d loss / d pred = grad_weight · scale_s · mask · sign(pred − tgt), sign(0) = 0.
@compute @workgroup_size(256)
fn l1_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let e = (wg.y * nwg.x + wg.x) * 256u + lid;
    if (e >= 3u * p.rows) { return; }
    let r = e / 3u;
    out[e] = p.grad_weight * scale[find_seq(p.row_start + r)] * mask[r] * sign(diff(e));
}

var<workgroup> part: array<f32, 64>;

// aux[s] = scale_s · Σ_{elements of s} |pred − tgt| · mask; one workgroup per sequence.
@compute @workgroup_size(64)
fn l1_partial(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let s = wg.x;
    // The rows of sequence s that fall in this chunk, as local element indices.
    let g0 = clamp(row_off(s), p.row_start, p.row_start + p.rows);
    let g1 = clamp(row_off(s + 1u), p.row_start, p.row_start + p.rows);
    let e0 = 3u * (g0 - p.row_start);
    let e1 = 3u * (g1 - p.row_start);
    var acc = 0.0;
    for (var e = e0 + lid; e < e1; e += 64u) {
        acc += abs(diff(e)) * mask[e / 3u];
    }
    part[lid] = acc;
    workgroupBarrier();
    for (var w = 32u; w > 0u; w /= 2u) {
        if (lid < w) { part[lid] += part[lid + w]; }
        workgroupBarrier();
    }
    if (lid == 0u) { aux[s] = scale[s] * part[0]; }
}

// out[0] = Σ_s aux[s], one workgroup.
@compute @workgroup_size(64)
fn l1_total(@builtin(local_invocation_index) lid: u32) {
    var acc = 0.0;
    for (var s = lid; s < p.b; s += 64u) { acc += aux[s]; }
    part[lid] = acc;
    workgroupBarrier();
    for (var w = 32u; w > 0u; w /= 2u) {
        if (lid < w) { part[lid] += part[lid + w]; }
        workgroupBarrier();
    }
    if (lid == 0u) { out[0] = part[0]; }
}
