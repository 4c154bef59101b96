// Multi-head self-attention within each sequence of a ragged batch (CSR rows), PyTorch's
// layout: qkv is [rows, 3d] with column blocks q | k | v (one linear layer's output), head h
// owns columns h·dh .. (h+1)·dh of each block, the output is [rows, d] with the heads
// concatenated. Query row r attends to the keys of its own sequence only:
//   P[r, j] = softmax_j(scale · q_r·k_j),  y_r = Σ_j P[r, j] v_j.
// The probabilities P are stored for the backward in a ragged buffer: sequence s with n rows
// owns heads·n² entries from heads·p_off[s]; head h, local query i, local key j is entry
// heads·p_off[s] + (h·n + i)·n + j. dS (the gradient of the scores) has the same layout.
// offs = [cam_off[0..=B], p_off[0..=B] from p_base, sequence of each row [rows] from s_base].
// One invocation per (row, head), each looping over the keys (or queries) of its sequence in
// a fixed order: no atomics, bitwise reproducible. Scalar accesses, so any head dim works.
// Large grids are 2-D: t = (gid.y · groups_x + gid.x) · 64 + lane, row = t / heads.

struct Attn {
    rows: u32, heads: u32, dh: u32, d: u32,
    p_base: u32, s_base: u32, scale: f32, flags: u32,   // flags: 1 = accumulate into the output
}

@group(0) @binding(0) var<uniform> p: Attn;
@group(0) @binding(1) var<storage, read> offs: array<u32>;
@group(0) @binding(2) var<storage, read> qkv: array<f32>;
@group(0) @binding(3) var<storage, read> probs: array<f32>;
@group(0) @binding(4) var<storage, read> dy: array<f32>;
@group(0) @binding(5) var<storage, read> ds: array<f32>;
@group(0) @binding(6) var<storage, read_write> out: array<f32>;

// Where one (row, head) lives: its sequence's first row c0 and length n, the local row i,
// the head h and the sequence's first P entry of head h (row i's scores start at pb + i·n).
struct Slot { r: u32, h: u32, c0: u32, n: u32, i: u32, pb: u32 }

fn slot(wg: vec3<u32>, nwg: vec3<u32>, lid: u32) -> Slot {
    let t = (wg.y * nwg.x + wg.x) * 64u + lid;
    var sl: Slot;
    sl.r = t / p.heads;
    sl.h = t % p.heads;
    if (sl.r >= p.rows) { return sl; }
    let s = offs[p.s_base + sl.r];
    sl.c0 = offs[s];
    sl.n = offs[s + 1u] - sl.c0;
    sl.i = sl.r - sl.c0;
    sl.pb = p.heads * offs[p.p_base + s] + sl.h * sl.n * sl.n;
    return sl;
}

fn ld() -> u32 { return 3u * p.d; }

// out = P: the scores of row r against every key of its sequence, then their softmax
// (max-subtracted); probs, dy and ds unused.
@compute @workgroup_size(64)
fn probs_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                 @builtin(local_invocation_index) lid: u32) {
    let sl = slot(wg, nwg, lid);
    if (sl.r >= p.rows) { return; }
    let q = sl.r * ld() + sl.h * p.dh;
    let row = sl.pb + sl.i * sl.n;
    var m = -3.0e38;
    for (var j = 0u; j < sl.n; j++) {
        let k = (sl.c0 + j) * ld() + p.d + sl.h * p.dh;
        var acc = 0.0;
        for (var c = 0u; c < p.dh; c++) { acc += qkv[q + c] * qkv[k + c]; }
        let l = acc * p.scale;
        out[row + j] = l;
        m = max(m, l);
    }
    var sum = 0.0;
    for (var j = 0u; j < sl.n; j++) {
        let e = exp(out[row + j] - m);
        out[row + j] = e;
        sum += e;
    }
    let inv = 1.0 / sum;
    for (var j = 0u; j < sl.n; j++) { out[row + j] = out[row + j] * inv; }
}

// out = y: y[r, h·dh + c] = Σ_j P[r, j] v_j[h·dh + c]; dy and ds unused.
@compute @workgroup_size(64)
fn output_forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_index) lid: u32) {
    let sl = slot(wg, nwg, lid);
    if (sl.r >= p.rows) { return; }
    let row = sl.pb + sl.i * sl.n;
    let v0 = 2u * p.d + sl.h * p.dh;
    for (var c = 0u; c < p.dh; c++) {
        var acc = 0.0;
        for (var j = 0u; j < sl.n; j++) { acc += probs[row + j] * qkv[(sl.c0 + j) * ld() + v0 + c]; }
        out[sl.r * p.d + sl.h * p.dh + c] = acc;
    }
}

// out = dS, the gradient of the scaled scores: dS[r, j] = P[r, j]·(dP[r, j] − Σ_k P[r, k] dP[r, k])
// with dP[r, j] = dy_r·v_j (per head); the first pass parks dP in out. ds unused.
@compute @workgroup_size(64)
fn scores_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32) {
    let sl = slot(wg, nwg, lid);
    if (sl.r >= p.rows) { return; }
    let row = sl.pb + sl.i * sl.n;
    let g = sl.r * p.d + sl.h * p.dh;
    let v0 = 2u * p.d + sl.h * p.dh;
    var pdp = 0.0;
    for (var j = 0u; j < sl.n; j++) {
        let v = (sl.c0 + j) * ld() + v0;
        var acc = 0.0;
        for (var c = 0u; c < p.dh; c++) { acc += dy[g + c] * qkv[v + c]; }
        out[row + j] = acc;
        pdp += probs[row + j] * acc;
    }
    for (var j = 0u; j < sl.n; j++) { out[row + j] = probs[row + j] * (out[row + j] - pdp); }
}

fn store(i: u32, v: f32) {
    if ((p.flags & 1u) != 0u) {
        out[i] = out[i] + v;
    } else {
        out[i] = v;
    }
}

// out = dqkv [rows, 3d] for row r, head h:
//   dq_r = scale Σ_j dS[r, j] k_j,  dk_r = scale Σ_i dS[i, r] q_i,  dv_r = Σ_i P[i, r] dy_i,
// i and j over the rows of r's sequence, in order.
@compute @workgroup_size(64)
fn qkv_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let sl = slot(wg, nwg, lid);
    if (sl.r >= p.rows) { return; }
    let row = sl.pb + sl.i * sl.n;
    let hc = sl.h * p.dh;
    let o = sl.r * ld() + hc;
    for (var c = 0u; c < p.dh; c++) {
        var dq = 0.0;
        var dk = 0.0;
        var dv = 0.0;
        for (var j = 0u; j < sl.n; j++) {
            let other = (sl.c0 + j) * ld() + hc + c;
            let col = sl.pb + j * sl.n + sl.i;
            dq += ds[row + j] * qkv[other + p.d];
            dk += ds[col] * qkv[other];
            dv += probs[col] * dy[(sl.c0 + j) * p.d + hc + c];
        }
        store(o + c, dq * p.scale);
        store(o + p.d + c, dk * p.scale);
        store(o + 2u * p.d + c, dv);
    }
}
