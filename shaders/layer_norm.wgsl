// LayerNorm over the last dimension, as torch.nn.LayerNorm: y = (x − mean)/sqrt(var + eps)·γ + β
// with the biased variance. x, y, dy are row-major [rows, d]; γ and β live in the parameter
// buffer at g_off and b_off; stats holds [mean, rstd] per row, written by `stats` and read by
// the other entry points (so the forward and the backward use the same numbers).
// Every reduction is a loop in a fixed order by one invocation: results are bitwise
// reproducible, and the parameter gradients need no atomics (one invocation per column
// sums over the rows). Scalar accesses, so any d works.
// Large row counts use a 2-D grid: idx = (gid.y · groups_x + gid.x) · 64 + lane.

struct Norm {
    rows: u32, d: u32, g_off: u32, b_off: u32,
    eps: f32, flags: u32, _p0: u32, _p1: u32,   // flags: 1 = accumulate into the output
}

@group(0) @binding(0) var<uniform> p: Norm;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> prm: array<f32>;
@group(0) @binding(3) var<storage, read> dy: array<f32>;
@group(0) @binding(4) var<storage, read> st: array<f32>;
@group(0) @binding(5) var<storage, read_write> out: array<f32>;

fn index(wg: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wg.y * nwg.x + wg.x) * 64u + lid;
}

// out[r] = [mean, 1/sqrt(var + eps)] of row r (two passes: the variance of the centred row).
@compute @workgroup_size(64)
fn stats(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let r = index(wg, nwg, lid);
    if (r >= p.rows) { return; }
    let base = r * p.d;
    var s = 0.0;
    for (var j = 0u; j < p.d; j++) { s += x[base + j]; }
    let mean = s / f32(p.d);
    var v = 0.0;
    for (var j = 0u; j < p.d; j++) {
        let c = x[base + j] - mean;
        v += c * c;
    }
    out[2u * r] = mean;
    out[2u * r + 1u] = 1.0 / sqrt(v / f32(p.d) + p.eps);
}

// out[r, j] = (x[r, j] − mean_r)·rstd_r·γ_j + β_j; dy unused.
@compute @workgroup_size(64)
fn forward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
           @builtin(local_invocation_index) lid: u32) {
    let r = index(wg, nwg, lid);
    if (r >= p.rows) { return; }
    let base = r * p.d;
    let mean = st[2u * r];
    let rstd = st[2u * r + 1u];
    for (var j = 0u; j < p.d; j++) {
        out[base + j] = (x[base + j] - mean) * rstd * prm[p.g_off + j] + prm[p.b_off + j];
    }
}

// dx (+)= rstd·(g − mean(g) − x̂·mean(g·x̂)) with g = dy·γ and x̂ the normalised row.
@compute @workgroup_size(64)
fn backward_input(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                  @builtin(local_invocation_index) lid: u32) {
    let r = index(wg, nwg, lid);
    if (r >= p.rows) { return; }
    let base = r * p.d;
    let mean = st[2u * r];
    let rstd = st[2u * r + 1u];
    var m1 = 0.0;
    var m2 = 0.0;
    for (var j = 0u; j < p.d; j++) {
        let g = dy[base + j] * prm[p.g_off + j];
        m1 += g;
        m2 += g * (x[base + j] - mean) * rstd;
    }
    m1 = m1 / f32(p.d);
    m2 = m2 / f32(p.d);
    for (var j = 0u; j < p.d; j++) {
        let g = dy[base + j] * prm[p.g_off + j];
        let v = rstd * (g - m1 - (x[base + j] - mean) * rstd * m2);
        if ((p.flags & 1u) != 0u) {
            out[base + j] = out[base + j] + v;
        } else {
            out[base + j] = v;
        }
    }
}

// The parameter gradients, added into the gradient buffer (out): dγ_j += Σ_r dy[r, j]·x̂[r, j],
// dβ_j += Σ_r dy[r, j], one invocation per column summing the rows in order; prm unused.
@compute @workgroup_size(64)
fn backward_params(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                   @builtin(local_invocation_index) lid: u32) {
    let j = index(wg, nwg, lid);
    if (j >= p.d) { return; }
    var dg = 0.0;
    var db = 0.0;
    for (var r = 0u; r < p.rows; r++) {
        let g = dy[r * p.d + j];
        dg += g * (x[r * p.d + j] - st[2u * r]) * st[2u * r + 1u];
        db += g;
    }
    out[p.g_off + j] = out[p.g_off + j] + dg;
    out[p.b_off + j] = out[p.b_off + j] + db;
}
