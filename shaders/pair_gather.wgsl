// Pair rows of a ragged batch, computed from the CSR offsets alone (SPEC §1 pair order:
// for j in 1..n, for i in 0..j: (i, j)). offs = [cam_off[0..=B], row_off[0..=B]].
// Modes: 0 relative-t (row p = (i, j)), 1 pair-t (rows 2p = (i, j), 2p+1 = (j, i)),
//        2 anchor (row k-1 = (0, k), k = 1..n-1: camera 0 paired with every other camera).
// The backward kernels are gathers over each camera's rows in a fixed order, never atomics,
// so gradients are bitwise reproducible. A dispatch may cover a chunk of the rows only:
// local row r is global row row_start + r (batches too large for one binding).

struct Pairs {
    b: u32, mode: u32, rows: u32, cams: u32,
    width: u32,     // columns per camera in the source (D, or H for the factorised layer)
    out_cols: u32,  // columns of the output
    src_rs: u32,    // row stride of the source
    bias_off: u32,
    row_start: u32, // first global row of this chunk; `rows` is the chunk's row count
    _p0: u32, _p1: u32, _p2: u32,
}

@group(0) @binding(0) var<uniform> p: Pairs;
@group(0) @binding(1) var<storage, read> offs: array<u32>;
@group(0) @binding(2) var<storage, read> src: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

const NONE: u32 = 0xffffffffu;

fn cam_off(s: u32) -> u32 { return offs[s]; }
fn row_off(s: u32) -> u32 { return offs[p.b + 1u + s]; }

// Largest s with off(s) <= x, for x < off(B); `rows` selects the row offsets.
fn find_seq(x: u32, rows: bool) -> u32 {
    var lo = 0u;
    var hi = p.b;
    while (hi - lo > 1u) {
        let mid = (lo + hi) / 2u;
        var o = cam_off(mid);
        if (rows) { o = row_off(mid); }
        if (o <= x) { lo = mid; } else { hi = mid; }
    }
    return lo;
}

fn tri(j: u32) -> u32 { return j * (j - 1u) / 2u; }

// Global (a, b) cameras of loss row r.
fn row_cameras(r: u32) -> vec2<u32> {
    let s = find_seq(r, true);
    let q = r - row_off(s);
    let base = cam_off(s);
    if (p.mode == 2u) {
        return vec2<u32>(base, base + q + 1u);
    }
    var pi = q;
    if (p.mode == 1u) { pi = q / 2u; }
    // j = the largest j with tri(j) <= pi; the float guess is exact up to rounding, fixed below.
    var j = u32((1.0 + sqrt(1.0 + 8.0 * f32(pi))) * 0.5);
    j = max(j, 1u);
    while (tri(j) > pi) { j -= 1u; }
    while (tri(j + 1u) <= pi) { j += 1u; }
    let i = pi - tri(j);
    if (p.mode == 1u && (q & 1u) == 1u) {
        return vec2<u32>(base + j, base + i);
    }
    return vec2<u32>(base + i, base + j);
}

// Naive pair rows: out[r] = [src[a] ; src[b]], out_cols = 2·width.
@compute @workgroup_size(64, 4)
fn gather(@builtin(global_invocation_id) gid: vec3<u32>) {
    let col = gid.x;
    let r = gid.y;
    if (col >= p.out_cols || r >= p.rows) { return; }
    let ab = row_cameras(p.row_start + r);
    var v: f32;
    if (col < p.width) {
        v = src[ab.x * p.src_rs + col];
    } else {
        v = src[ab.y * p.src_rs + col - p.width];
    }
    out[r * p.out_cols + col] = v;
}

// Factorised first layer: out[r, h] = A[a, h] + B[b, h] + bias[h], with src = [A | B] per
// camera (src_rs = 2·width) and out_cols = width.
@compute @workgroup_size(64, 4)
fn gather_add(@builtin(global_invocation_id) gid: vec3<u32>) {
    let h = gid.x;
    let r = gid.y;
    if (h >= p.out_cols || r >= p.rows) { return; }
    let ab = row_cameras(p.row_start + r);
    out[r * p.out_cols + h] =
        src[ab.x * p.src_rs + h] + src[ab.y * p.src_rs + p.width + h] + bias[p.bias_off + h];
}

// src[(global row g) − row_start, col] if g lies in this chunk, else 0.
fn chunk_src(g: u32, col: u32) -> f32 {
    if (g < p.row_start || g >= p.row_start + p.rows) { return 0.0; }
    return src[(g - p.row_start) * p.src_rs + col];
}

// Sum over the rows (of this chunk) in which camera c (local index i of a sequence of n)
// takes role a and role b, reading source columns ca (role a) and cb (role b); NONE skips.
fn camera_sum(c: u32, ca: u32, cb: u32) -> f32 {
    let s = find_seq(c, false);
    let base = cam_off(s);
    let n = cam_off(s + 1u) - base;
    let i = c - base;
    let r0 = row_off(s);
    var acc = 0.0;
    if (p.mode == 2u) {
        if (i == 0u) {
            if (ca != NONE) {
                for (var q = 0u; q + 1u < n; q++) { acc += chunk_src(r0 + q, ca); }
            }
        } else if (cb != NONE) {
            acc += chunk_src(r0 + i - 1u, cb);
        }
        return acc;
    }
    for (var j = 0u; j < n; j++) {
        if (j == i) { continue; }
        let lo = min(i, j);
        let hi = max(i, j);
        let pi = tri(hi) + lo;
        var ra: u32;  // row where c is camera a
        var rb: u32;  // row where c is camera b (NONE if there is none)
        if (p.mode == 1u) {
            if (i == lo) { ra = 2u * pi; rb = 2u * pi + 1u; } else { ra = 2u * pi + 1u; rb = 2u * pi; }
        } else {
            if (i == lo) { ra = pi; rb = NONE; } else { ra = NONE; rb = pi; }
        }
        if (ra != NONE && ca != NONE) { acc += chunk_src(r0 + ra, ca); }
        if (rb != NONE && cb != NONE) { acc += chunk_src(r0 + rb, cb); }
    }
    return acc;
}

// Backward of `gather`: dF[c, d] = Σ_{rows with a = c} dX[r, d] + Σ_{rows with b = c} dX[r, width + d].
@compute @workgroup_size(64, 4)
fn scatter(@builtin(global_invocation_id) gid: vec3<u32>) {
    let d = gid.x;
    let c = gid.y;
    if (d >= p.out_cols || c >= p.cams) { return; }
    out[c * p.out_cols + d] = camera_sum(c, d, p.width + d);
}

// Backward of `gather_add`: dA[c, h] = Σ_{a = c} de[r, h] in columns [0, width),
// dB[c, h] = Σ_{b = c} de[r, h] in columns [width, 2·width).
@compute @workgroup_size(64, 4)
fn scatter_split(@builtin(global_invocation_id) gid: vec3<u32>) {
    let col = gid.x;
    let c = gid.y;
    if (col >= p.out_cols || c >= p.cams) { return; }
    var v: f32;
    if (col < p.width) {
        v = camera_sum(c, col, NONE);
    } else {
        v = camera_sum(c, NONE, col - p.width);
    }
    out[c * p.out_cols + col] = v;
}
