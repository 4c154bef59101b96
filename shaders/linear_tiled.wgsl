// The workgroup-tiled dense layers (after shaders/linear_common.wgsl, shaders/linear_ab.wgsl
// or linear_ab_vec4.wgsl (scalar or vec4 global loads, VEC4), and a prelude from
// src/ops/linear.rs that sets WG_M and TM: 16 and 4 for 256 invocations, 8 and 8 for 128).
// A workgroup computes a BM × BN = 64 × 64 tile of C in K-steps of BK = 16: its invocations
// copy the A tile (BM × BK) and the B tile (BK × BN) into workgroup memory, consecutive
// invocations reading consecutive addresses of whichever dimension of the view is contiguous
// (one entry point per layout, so the copy's index arithmetic has no runtime stride there),
// then each accumulates TM × 4 outputs from vec4 reads of the tiles: TM / 4 + 1 vec4 reads
// per 4·TM FMAs. Loads past the matrix's edges are guarded (they read 0), never left to robust
// buffer access. The result goes through the same epilogue as `gemm`'s; with p.k_split > 0
// the workgroup z sums only reduction steps z·k_split .. (z + 1)·k_split and writes the raw
// sum at rows z·m.. of C (a scratch buffer), which `split_sum` adds in order.
//   tiled_fwd: A(m, k) k-contiguous (a_cs = 1), B(k, n) k-contiguous (b_rs = 1): X·Wᵀ
//   tiled_dx:  A k-contiguous, B(k, n) n-contiguous (b_cs = 1): dY·W
//   tiled_dw:  A(m, k) m-contiguous (a_rs = 1), B n-contiguous: dYᵀ·X

const WG_N: u32 = 16u;
const TN: u32 = 4u;
const BK: u32 = 16u;
const BM: u32 = WG_M * TM;
const BN: u32 = WG_N * TN;
const WG: u32 = WG_M * WG_N;
// Tile rows in vec4s, plus one: the k-contiguous copies store a column of the tile per
// invocation group, and the pad spreads those stores over the memory banks.
const AS_ROW: u32 = BM / 4u + 1u;
const BS_ROW: u32 = BN / 4u + 1u;

var<workgroup> a_tile: array<vec4<f32>, BK * AS_ROW>;
var<workgroup> b_tile: array<vec4<f32>, BK * BS_ROW>;

fn put_a(kk: u32, r: u32, v: f32) {
    a_tile[kk * AS_ROW + r / 4u][r % 4u] = v;
}

fn put_b(kk: u32, col: u32, v: f32) {
    b_tile[kk * BS_ROW + col / 4u][col % 4u] = v;
}

// A's tile, k-contiguous: consecutive invocations along k.
fn load_a_k(m0: u32, k0: u32, k1: u32, lid: u32) {
    for (var i = 0u; i < BM * BK / WG; i++) {
        let e = i * WG + lid;
        let r = e / BK;
        let kk = e % BK;
        var v = 0.0;
        if (m0 + r < p.m && k0 + kk < k1) {
            v = a_at(p.a_off + (m0 + r) * p.a_rs + k0 + kk);
        }
        put_a(kk, r, v);
    }
}

// A's tile, m-contiguous: consecutive invocations along m.
fn load_a_m(m0: u32, k0: u32, k1: u32, lid: u32) {
    for (var i = 0u; i < BM * BK / WG; i++) {
        let e = i * WG + lid;
        let r = e % BM;
        let kk = e / BM;
        var v = 0.0;
        if (m0 + r < p.m && k0 + kk < k1) {
            v = a_at(p.a_off + (k0 + kk) * p.a_cs + m0 + r);
        }
        put_a(kk, r, v);
    }
}

// B's tile, k-contiguous (the forward's Wᵀ: rows of W).
fn load_b_k(n0: u32, k0: u32, k1: u32, lid: u32) {
    for (var i = 0u; i < BN * BK / WG; i++) {
        let e = i * WG + lid;
        let col = e / BK;
        let kk = e % BK;
        var v = 0.0;
        if (n0 + col < p.n && k0 + kk < k1) {
            v = b_at(p.b_off + (n0 + col) * p.b_cs + k0 + kk);
        }
        put_b(kk, col, v);
    }
}

// B's tile, n-contiguous.
fn load_b_n(n0: u32, k0: u32, k1: u32, lid: u32) {
    for (var i = 0u; i < BN * BK / WG; i++) {
        let e = i * WG + lid;
        let col = e % BN;
        let kk = e / BN;
        var v = 0.0;
        if (n0 + col < p.n && k0 + kk < k1) {
            v = b_at(p.b_off + (k0 + kk) * p.b_rs + n0 + col);
        }
        put_b(kk, col, v);
    }
}

// The same copies from vec4 loads (shaders/linear_ab_vec4.wgsl: offsets, strides and the
// contiguous extent multiples of 4, so a vec4 is wholly inside or wholly outside the guards,
// and the tiles hold the same values as the scalar copies'): a quarter of the loads, each
// invocation reading 16 consecutive bytes.
fn load_a_k4(m0: u32, k0: u32, k1: u32, lid: u32) {
    for (var i = 0u; i < BM * BK / (4u * WG); i++) {
        let e = i * WG + lid;
        let r = e / (BK / 4u);
        let kk = 4u * (e % (BK / 4u));
        var v = vec4<f32>(0.0);
        if (m0 + r < p.m && k0 + kk < k1) {
            v = a4_at(p.a_off + (m0 + r) * p.a_rs + k0 + kk);
        }
        put_a(kk, r, v.x);
        put_a(kk + 1u, r, v.y);
        put_a(kk + 2u, r, v.z);
        put_a(kk + 3u, r, v.w);
    }
}

fn load_a_m4(m0: u32, k0: u32, k1: u32, lid: u32) {
    for (var i = 0u; i < BM * BK / (4u * WG); i++) {
        let e = i * WG + lid;
        let r = 4u * (e % (BM / 4u));
        let kk = e / (BM / 4u);
        var v = vec4<f32>(0.0);
        if (m0 + r < p.m && k0 + kk < k1) {
            v = a4_at(p.a_off + (k0 + kk) * p.a_cs + m0 + r);
        }
        a_tile[kk * AS_ROW + r / 4u] = v;
    }
}

fn load_b_k4(n0: u32, k0: u32, k1: u32, lid: u32) {
    for (var i = 0u; i < BN * BK / (4u * WG); i++) {
        let e = i * WG + lid;
        let col = e / (BK / 4u);
        let kk = 4u * (e % (BK / 4u));
        var v = vec4<f32>(0.0);
        if (n0 + col < p.n && k0 + kk < k1) {
            v = b4_at(p.b_off + (n0 + col) * p.b_cs + k0 + kk);
        }
        put_b(kk, col, v.x);
        put_b(kk + 1u, col, v.y);
        put_b(kk + 2u, col, v.z);
        put_b(kk + 3u, col, v.w);
    }
}

fn load_b_n4(n0: u32, k0: u32, k1: u32, lid: u32) {
    for (var i = 0u; i < BN * BK / (4u * WG); i++) {
        let e = i * WG + lid;
        let col = 4u * (e % (BN / 4u));
        let kk = e / (BN / 4u);
        var v = vec4<f32>(0.0);
        if (n0 + col < p.n && k0 + kk < k1) {
            v = b4_at(p.b_off + (k0 + kk) * p.b_rs + n0 + col);
        }
        b_tile[kk * BS_ROW + col / 4u] = v;
    }
}

// The tile product. a_k: A is k-contiguous (else m-contiguous); b_k: B is k-contiguous (else
// n-contiguous). Every call passes constants and VEC4 is the module's constant, so the
// branches fold away.
fn tiled(wg: vec3<u32>, lid: vec3<u32>, a_k: bool, b_k: bool) {
    let li = lid.y * WG_N + lid.x;
    let m0 = wg.y * BM;
    let n0 = wg.x * BN;
    var k0 = 0u;
    var k1 = p.k;
    if (p.k_split != 0u) {
        k0 = min(p.k, wg.z * p.k_split);
        k1 = min(p.k, k0 + p.k_split);
    }
    var acc: array<vec4<f32>, TM>;
    for (var i = 0u; i < TM; i++) {
        acc[i] = vec4<f32>(0.0);
    }
    for (var kb = k0; kb < k1; kb += BK) {
        if (VEC4 && a_k) {
            load_a_k4(m0, kb, k1, li);
        } else if (VEC4) {
            load_a_m4(m0, kb, k1, li);
        } else if (a_k) {
            load_a_k(m0, kb, k1, li);
        } else {
            load_a_m(m0, kb, k1, li);
        }
        if (VEC4 && b_k) {
            load_b_k4(n0, kb, k1, li);
        } else if (VEC4) {
            load_b_n4(n0, kb, k1, li);
        } else if (b_k) {
            load_b_k(n0, kb, k1, li);
        } else {
            load_b_n(n0, kb, k1, li);
        }
        workgroupBarrier();
        // Steps past k1 multiply zeros: every invocation runs all BK.
        for (var kk = 0u; kk < BK; kk++) {
            let bv = b_tile[kk * BS_ROW + lid.x];
            for (var q = 0u; q < TM / 4u; q++) {
                let av = a_tile[kk * AS_ROW + lid.y * (TM / 4u) + q];
                acc[4u * q] += av.x * bv;
                acc[4u * q + 1u] += av.y * bv;
                acc[4u * q + 2u] += av.z * bv;
                acc[4u * q + 3u] += av.w * bv;
            }
        }
        workgroupBarrier();
    }
    let r0 = m0 + lid.y * TM;
    let c0 = n0 + lid.x * TN;
    if (p.k_split != 0u) {
        // A raw partial sum of slice wg.z.
        for (var i = 0u; i < TM; i++) {
            let m = r0 + i;
            for (var j = 0u; j < TN; j++) {
                let n = c0 + j;
                if (m < p.m && n < p.n) {
                    c[p.c_off + (wg.z * p.m + m) * p.c_rs + n] = acc[i][j];
                }
            }
        }
        return;
    }
    var bv = vec4<f32>(0.0);
    if ((p.flags & BIAS) != 0u) {
        for (var j = 0u; j < TN; j++) {
            bv[j] = bias_at(p.bias_off + min(c0 + j, p.n - 1u));
        }
    }
    for (var i = 0u; i < TM; i++) {
        let m = r0 + i;
        let v4 = acc[i] + bv;
        for (var j = 0u; j < TN; j++) {
            let n = c0 + j;
            if (m < p.m && n < p.n) {
                let idx = p.c_off + m * p.c_rs + n;
                var v = epilogue(v4[j], idx);
                if ((p.flags & ACCUMULATE) != 0u) {
                    v += c[idx];
                }
                store(v, idx);
            }
        }
    }
}

@compute @workgroup_size(WG_N, WG_M)
fn tiled_fwd(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    tiled(wg, lid, true, true);
}

@compute @workgroup_size(WG_N, WG_M)
fn tiled_dx(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    tiled(wg, lid, true, false);
}

@compute @workgroup_size(WG_N, WG_M)
fn tiled_dw(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    tiled(wg, lid, false, false);
}
