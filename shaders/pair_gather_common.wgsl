// Pair rows of a ragged batch (docs/spec.md §1 pair order: for j in 1..n, for i in 0..j: (i, j)).
// Modes: relative-t (row p = (i, j)), pair-t (rows 2p = (i, j), 2p+1 = (j, i)), anchor
// (row k-1 = (0, k): camera 0 against every other camera).
// Which cameras a row pairs, and which rows a camera appears in, are index tables built
// once per batch layout (see PairIndex): computing them per element cost more than the data
// movement on CPU implementations, where every buffer access is a loop over the SIMD lanes.
// offs = [cam_off[0..=B], row_off[0..=B], (a, b) per row, entry offsets per camera [N+1],
// entries (2·row + role, role 0 = a, 1 = b) in a fixed order].
// The backward kernels are gathers over each camera's entries in that fixed order, never
// atomics, so gradients are bitwise reproducible. A dispatch may cover a chunk of the rows
// only: local row r is global row row_start + r (batches too large for one binding).
// Each invocation handles 4 consecutive columns of one row (or camera).
//
// This part is shared by two modules that differ only in how src, bias and out are read and
// written: pair_gather.wgsl (scalar elements, any width) and pair_gather_vec4.wgsl (one vec4
// per quad, where the widths and offsets are multiples of 4: on CPU implementations every
// buffer access is a loop over the SIMD lanes, so a quarter as many accesses pay). Each
// module defines ld_src(e, n) / ld_bias(e, n) (elements e .. e+n−1 as a vec4, zero past n)
// and st_out(e, n, v) (the first n components of v from element e), and `gather`; the same
// arithmetic runs on the same elements in both, so they agree bitwise.

struct Pairs {
    b: u32, mode: u32, rows: u32, cams: u32,
    width: u32,     // columns per camera in the source (D, or H for the factorised layer)
    out_cols: u32,  // columns of the output
    src_rs: u32,    // row stride of the source
    bias_off: u32,
    row_start: u32, // first global row of this chunk; `rows` is the chunk's row count
    ab_base: u32,   // offs index of the (a, b) table
    ent_off_base: u32,
    ent_base: u32,
    flags: u32,     // gather_add: 1 = leaky ReLU of the sum (the activation's epilogue)
    slope: f32,
    _p0: u32, _p1: u32,
}

@group(0) @binding(0) var<uniform> p: Pairs;
@group(0) @binding(1) var<storage, read> offs: array<u32>;

const NONE: u32 = 0xffffffffu;

// Global (a, b) cameras of local row r.
fn row_cameras(r: u32) -> vec2<u32> {
    let g = p.row_start + r;
    return vec2<u32>(offs[p.ab_base + 2u * g], offs[p.ab_base + 2u * g + 1u]);
}

// Factorised first layer: out[r, h] = A[a, h] + B[b, h] + bias[h], with src = [A | B] per
// camera (src_rs = 2·width) and out_cols = width; with flags & 1 the leaky ReLU of that sum
// (the prelude's, as the element-wise kernel and the dense layers' epilogue apply it).
@compute @workgroup_size(64, 4)
fn gather_add(@builtin(global_invocation_id) gid: vec3<u32>) {
    let r = gid.y;
    let h = 4u * gid.x;
    if (h >= p.out_cols || r >= p.rows) { return; }
    let n = min(4u, p.out_cols - h);
    let ab = row_cameras(r);
    var v = ld_src(ab.x * p.src_rs + h, n) + ld_src(ab.y * p.src_rs + p.width + h, n) + ld_bias(p.bias_off + h, n);
    if ((p.flags & 1u) != 0u) {
        v = lrelu4(v, p.slope);
    }
    st_out(r * p.out_cols + h, n, v);
}

// Σ over camera c's rows in this chunk of src[row, ca] (role a) and src[row, cb] (role b),
// for the `n` (1 to 4) consecutive column pairs from there; NONE skips a role. Columns past
// the `n` are never read, so the last quad of a row stays inside the row.
fn camera_sum(c: u32, ca: u32, cb: u32, n: u32) -> vec4<f32> {
    var acc = vec4<f32>(0.0);
    let e0 = offs[p.ent_off_base + c];
    let e1 = offs[p.ent_off_base + c + 1u];
    for (var e = e0; e < e1; e++) {
        let entry = offs[p.ent_base + e];
        let g = entry >> 1u;
        if (g < p.row_start || g >= p.row_start + p.rows) { continue; }
        var col = ca;
        if ((entry & 1u) == 1u) { col = cb; }
        if (col == NONE) { continue; }
        acc += ld_src((g - p.row_start) * p.src_rs + col, n);
    }
    return acc;
}

// Backward of `gather`: dF[c, d] = Σ_{rows with a = c} dX[r, d] + Σ_{rows with b = c} dX[r, width + d].
@compute @workgroup_size(64, 4)
fn scatter(@builtin(global_invocation_id) gid: vec3<u32>) {
    let d = 4u * gid.x;
    let c = gid.y;
    if (d >= p.width || c >= p.cams) { return; }
    let n = min(4u, p.width - d);
    st_out(c * p.out_cols + d, n, camera_sum(c, d, p.width + d, n));
}

// Backward of `gather_add`: dA[c, h] = Σ_{a = c} de[r, h] in columns [0, width),
// dB[c, h] = Σ_{b = c} de[r, h] in columns [width, 2·width). Groups of 4 never straddle
// the halves: x counts the quads of the A half, then those of the B half.
@compute @workgroup_size(64, 4)
fn scatter_split(@builtin(global_invocation_id) gid: vec3<u32>) {
    let quads = (p.width + 3u) / 4u;
    let c = gid.y;
    if (gid.x >= 2u * quads || c >= p.cams) { return; }
    if (gid.x < quads) {
        let h = 4u * gid.x;
        let n = min(4u, p.width - h);
        st_out(c * p.out_cols + h, n, camera_sum(c, h, NONE, n));
    } else {
        let h = 4u * (gid.x - quads);
        let n = min(4u, p.width - h);
        st_out(c * p.out_cols + p.width + h, n, camera_sum(c, NONE, h, n));
    }
}
