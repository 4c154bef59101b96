// Dense layers: C (+)= A·B (+ bias) over strided views, so that one kernel serves
//   forward  Y  = X Wᵀ + b   (B = Wᵀ: b_rs = 1, b_cs = ldw)
//   backward dX = dY W        (B = W:  b_rs = ldw, b_cs = 1)
//            dW = dYᵀ X       (A = dYᵀ: a_rs = 1, a_cs = ldy)
// Views into a flat parameter buffer are element offsets plus strides, so the factorised
// first layer can use the two halves [W_a | W_b] of embed_feature.weight in place.
// Each invocation owns a 4×4 tile of C: 16 FMAs per 8 loads, no workgroup memory (barriers
// are expensive on CPU Vulkan implementations).
// Fused epilogues (so that no element-wise pass follows a dense layer):
//   flags & 4: leaky ReLU of the result, y = v > 0 ? v : slope·v (a forward LinearAct);
//   flags & 8: the result times lrelu'(g) with g the gate read through the bias binding at
//              C's index (dX of a layer whose input was a LinearAct's output: lrelu' from the
//              output's sign is exact for slope ≥ 0). The host never combines 8 with 1 or 2.
//   flags & 16: the residual, read through the bias binding at C's index, added to the result
//              before flag 4's leaky ReLU (the residual block's last layer); the bias is then
//              read through the B binding (the weights' buffer). Never with 1.
//   flags & 32: besides C, the leaky ReLU of the result written to aux at C's index (a layer
//              whose output feeds both a residual and an activation: block1.3). Never with 1,
//              4 or 16.
//   flags & 64: aux, read at C's index, added to the result after flag 8's derivative (the dX
//              of block2.1 adds the residual's share of the same gradient). Never with 1.

struct Gemm {
    m: u32, n: u32, k: u32, flags: u32,      // flags: 1 = accumulate into C, 2 = add bias, 4..64 epilogues
    a_off: u32, a_rs: u32, a_cs: u32, bias_off: u32,
    b_off: u32, b_rs: u32, b_cs: u32, slope: f32,
    c_off: u32, c_rs: u32, _p2: u32, _p3: u32,
}

@group(0) @binding(0) var<uniform> p: Gemm;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;
@group(0) @binding(5) var<storage, read_write> aux: array<f32>;

// The bias element at i: through the bias binding, or with a residual there (flag 16)
// through the B binding.
fn bias_at(i: u32) -> f32 {
    if ((p.flags & 16u) != 0u) {
        return b[i];
    }
    return bias[i];
}

// The epilogue of one output element at C index idx (before any accumulation into C).
fn epilogue(v: f32, idx: u32) -> f32 {
    var r = v;
    if ((p.flags & 16u) != 0u) {
        r = r + bias[idx];
    }
    if ((p.flags & 4u) != 0u) {
        r = select(p.slope * r, r, r > 0.0);
    }
    if ((p.flags & 8u) != 0u) {
        r = r * select(p.slope, 1.0, bias[idx] > 0.0);
    }
    if ((p.flags & 64u) != 0u) {
        r = r + aux[idx];
    }
    return r;
}

// Stores one complete output element at C index idx, and with flag 32 its leaky ReLU in aux.
fn store(v: f32, idx: u32) {
    c[idx] = v;
    if ((p.flags & 32u) != 0u) {
        aux[idx] = select(p.slope * v, v, v > 0.0);
    }
}

@compute @workgroup_size(8, 8)
fn gemm(@builtin(global_invocation_id) gid: vec3<u32>) {
    let n0 = gid.x * 4u;
    let m0 = gid.y * 4u;
    if (m0 >= p.m || n0 >= p.n) {
        return;
    }
    // Clamp instead of branching: rows/columns past the edge compute garbage that is never stored.
    var ar: vec4<u32>;
    var bc: vec4<u32>;
    for (var i = 0u; i < 4u; i++) {
        ar[i] = p.a_off + min(m0 + i, p.m - 1u) * p.a_rs;
        bc[i] = p.b_off + min(n0 + i, p.n - 1u) * p.b_cs;
    }
    var acc0 = vec4<f32>(0.0);
    var acc1 = vec4<f32>(0.0);
    var acc2 = vec4<f32>(0.0);
    var acc3 = vec4<f32>(0.0);
    for (var kk = 0u; kk < p.k; kk++) {
        let ak = kk * p.a_cs;
        let bk = kk * p.b_rs;
        let bv = vec4<f32>(b[bc.x + bk], b[bc.y + bk], b[bc.z + bk], b[bc.w + bk]);
        acc0 += a[ar.x + ak] * bv;
        acc1 += a[ar.y + ak] * bv;
        acc2 += a[ar.z + ak] * bv;
        acc3 += a[ar.w + ak] * bv;
    }
    var bv = vec4<f32>(0.0);
    if ((p.flags & 2u) != 0u) {
        for (var j = 0u; j < 4u; j++) {
            bv[j] = bias_at(p.bias_off + min(n0 + j, p.n - 1u));
        }
    }
    let accs = array<vec4<f32>, 4>(acc0 + bv, acc1 + bv, acc2 + bv, acc3 + bv);
    for (var i = 0u; i < 4u; i++) {
        let m = m0 + i;
        if (m >= p.m) {
            break;
        }
        for (var j = 0u; j < 4u; j++) {
            let n = n0 + j;
            if (n < p.n) {
                let idx = p.c_off + m * p.c_rs + n;
                var v = epilogue(accs[i][j], idx);
                if ((p.flags & 1u) != 0u) {
                    v += c[idx];
                }
                store(v, idx);
            }
        }
    }
}

// C for at most 4 columns (the 3-wide decode layer): one invocation per row, every lane busy.
@compute @workgroup_size(64)
fn gemm_skinny(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let m = (wg.y * nwg.x + wg.x) * 64u + lid;
    if (m >= p.m) {
        return;
    }
    var acc = vec4<f32>(0.0);
    var bc: vec4<u32>;
    for (var j = 0u; j < 4u; j++) {
        bc[j] = p.b_off + min(j, p.n - 1u) * p.b_cs;
    }
    let ar = p.a_off + m * p.a_rs;
    for (var kk = 0u; kk < p.k; kk++) {
        let bk = kk * p.b_rs;
        acc += a[ar + kk * p.a_cs] * vec4<f32>(b[bc.x + bk], b[bc.y + bk], b[bc.z + bk], b[bc.w + bk]);
    }
    for (var j = 0u; j < p.n; j++) {
        var v = acc[j];
        if ((p.flags & 2u) != 0u) {
            v += bias_at(p.bias_off + j);
        }
        let idx = p.c_off + m * p.c_rs + j;
        v = epilogue(v, idx);
        if ((p.flags & 1u) != 0u) {
            v += c[idx];
        }
        store(v, idx);
    }
}

// db[n] (+)= Σ_m dY[m, n] with dY read through the A view (a_off, a_rs) and db written at
// c_off: one invocation per column, rows summed in order, so the result is deterministic.
@compute @workgroup_size(64)
fn col_sum(@builtin(global_invocation_id) gid: vec3<u32>) {
    let n = gid.x;
    if (n >= p.n) {
        return;
    }
    var s = 0.0;
    for (var m = 0u; m < p.m; m++) {
        s += a[p.a_off + m * p.a_rs + n];
    }
    if ((p.flags & 1u) != 0u) {
        s += c[p.c_off + n];
    }
    c[p.c_off + n] = s;
}

// The k-block-major layout the CPU-tuned dW kernel streams (shaders/linear_cpu.rs):
//   c[(blk·I + i)·RB + t] = A(i, blk·RB + t), zero past RD, for blk < ceil(RD / RB),
// reading A(i, r) through the strided A view; m = I, k = RD, n = RB. One invocation per
// element of the output, on a 2-D grid of 64-wide workgroups.
@compute @workgroup_size(64)
fn pack_blocks(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
               @builtin(local_invocation_index) lid: u32) {
    let e = (wg.y * nwg.x + wg.x) * 64u + lid;
    let rb = p.n;
    let nb = (p.k + rb - 1u) / rb;
    if (e >= nb * p.m * rb) {
        return;
    }
    let plane = p.m * rb;
    let blk = e / plane;
    let rem = e - blk * plane;
    let i = rem / rb;
    let r = blk * rb + (rem - i * rb);
    var v = 0.0;
    if (r < p.k) {
        v = a[p.a_off + i * p.a_rs + r * p.a_cs];
    }
    c[p.c_off + e] = v;
}
