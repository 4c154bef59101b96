// One fused AdamW step over the flat parameter buffer, mirroring torch.optim.AdamW
// (single-tensor path, amsgrad off) operation by operation so results match in f32:
//   θ ← θ·(1 − lr·wd);  m ← lerp(m, g, 1 − β1);  v ← v·β2 + (1 − β2)·g·g
//   θ ← θ − step_size · m / (√v / √(1 − β2^t) + eps),  step_size = lr / (1 − β1^t).
// The step counter t lives on the GPU (state[0]) and the per-step scalars come from a table
// computed in f64 on the host, so a step whose gradients are not finite (state[1] ≠ 0, set by
// check_finite) is skipped entirely — parameters, moments and t unchanged — without the host
// having to wait for the GPU in the middle of a step.

struct AdamW {
    len: u32, table_len: u32, _p1: u32, _p2: u32,
    decay: f32,        // 1 − lr·wd
    w1: f32,           // 1 − β1 (lerp weight)
    beta2: f32,
    w2: f32,           // 1 − β2
    eps: f32,
    _p3: u32, _p4: u32, _p5: u32,
}

@group(0) @binding(0) var<uniform> p: AdamW;
// One vec4 per invocation (the flat buffer's length is a multiple of 64; `len` counts vec4s):
// fewer, wider buffer accesses pay on CPU implementations.
@group(0) @binding(1) var<storage, read_write> theta: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> grad: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> m: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read_write> v: array<vec4<f32>>;
// state[0] = steps applied, state[1] = non-finite gradient seen in this step.
@group(0) @binding(5) var<storage, read_write> state: array<atomic<u32>>;
// table[2(t−1)] = step_size(t), table[2(t−1)+1] = √(1 − β2^t).
@group(0) @binding(6) var<storage, read> table: array<f32>;

fn flat(wg: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wg.y * nwg.x + wg.x) * 256u + lid;
}

@compute @workgroup_size(256)
fn check_finite(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                @builtin(local_invocation_index) lid: u32) {
    let i = flat(wg, nwg, lid);
    if (i >= p.len) { return; }
    // Exponent bits all ones ⇔ Inf or NaN (a float compare could be optimised away for NaN).
    let e = bitcast<vec4<u32>>(grad[i]) & vec4<u32>(0x7f800000u);
    if (any(e == vec4<u32>(0x7f800000u))) {
        atomicOr(&state[1], 1u);
    }
}

@compute @workgroup_size(256)
fn adamw(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let i = flat(wg, nwg, lid);
    if (i >= p.len || atomicLoad(&state[1]) != 0u) { return; }
    let t = atomicLoad(&state[0]);   // steps applied before this one
    if (t >= p.table_len) { return; }
    let step_size = table[2u * t];
    let bc2_sqrt = table[2u * t + 1u];
    let g = grad[i];
    let th = theta[i] * p.decay;
    // torch's lerp with weight < 0.5: self + weight · (end − self)
    let mi = m[i] + p.w1 * (g - m[i]);
    let vi = v[i] * p.beta2 + p.w2 * g * g;
    let denom = sqrt(vi) / bc2_sqrt + p.eps;
    m[i] = mi;
    v[i] = vi;
    theta[i] = th + (-step_size) * (mi / denom);
}

// After `adamw`: count the step if it was applied. The flag stays for the host to read.
@compute @workgroup_size(1)
fn commit() {
    if (atomicLoad(&state[1]) == 0u) {
        atomicAdd(&state[0], 1u);
    }
}

// Before the next check: the flag of the previous step, kept for the host to read, is reset.
@compute @workgroup_size(1)
fn reset_flag() {
    atomicStore(&state[1], 0u);
}
