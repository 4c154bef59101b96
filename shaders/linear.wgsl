// The strided kernels (after shaders/linear_common.wgsl). `gemm`: each invocation owns a 4×4
// tile of C, 16 FMAs per 8 loads, no workgroup memory (barriers are expensive on CPU Vulkan
// implementations); the portable path's fallback where the tiled kernels do not fit.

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
    if ((p.flags & BIAS) != 0u) {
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
                if ((p.flags & ACCUMULATE) != 0u) {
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
        if ((p.flags & BIAS) != 0u) {
            v += bias_at(p.bias_off + j);
        }
        let idx = p.c_off + m * p.c_rs + j;
        v = epilogue(v, idx);
        if ((p.flags & ACCUMULATE) != 0u) {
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
    if ((p.flags & ACCUMULATE) != 0u) {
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

// The second pass of split-K and of the parallel bias gradient: C (+)= Σ_{z < splits} A[z·m·n + e]
// (+ bias) for the e-th element of C (row e / n, column e % n), the slices added in order z =
// 0, 1, … (deterministic), then the epilogue, as `gemm` would apply it to the whole sum.
@compute @workgroup_size(64)
fn split_sum(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
             @builtin(local_invocation_index) lid: u32) {
    let e = (wg.y * nwg.x + wg.x) * 64u + lid;
    let plane = p.m * p.n;
    if (e >= plane) {
        return;
    }
    let row = e / p.n;
    let col = e - row * p.n;
    var s = 0.0;
    for (var z = 0u; z < p.splits; z++) {
        s += a[p.a_off + z * plane + e];
    }
    if ((p.flags & BIAS) != 0u) {
        s += bias_at(p.bias_off + col);
    }
    let idx = p.c_off + row * p.c_rs + col;
    var v = epilogue(s, idx);
    if ((p.flags & ACCUMULATE) != 0u) {
        v += c[idx];
    }
    store(v, idx);
}

// The first pass of the parallel bias gradient: C[c_off + chunk·n + col] = Σ of A's rows
// chunk·k .. min(m, (chunk + 1)·k) in column col (A row-major through a_off, a_rs), rows in
// order; one invocation per column of a chunk, chunk = workgroup_id.y.
@compute @workgroup_size(64)
fn col_partial(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_index) lid: u32) {
    let col = wg.x * 64u + lid;
    if (col >= p.n) {
        return;
    }
    let r0 = wg.y * p.k;
    let r1 = min(p.m, r0 + p.k);
    var s = 0.0;
    for (var r = r0; r < r1; r++) {
        s += a[p.a_off + r * p.a_rs + col];
    }
    c[p.c_off + wg.y * p.n + col] = s;
}
