// One fused AdamW step over the flat parameter buffer, mirroring torch.optim.AdamW
// (single-tensor path, amsgrad off) operation by operation so results match in f32:
//   θ ← θ·(1 − lr·wd);  m ← lerp(m, g, 1 − β1);  v ← v·β2 + (1 − β2)·g·g
//   θ ← θ − step_size · m / (√v / √(1 − β2^t) + eps),  step_size = lr / (1 − β1^t).
// Scalars are computed in f64 on the host and rounded to f32, as PyTorch does.

struct AdamW {
    len: u32, _p0: u32, _p1: u32, _p2: u32,
    decay: f32,        // 1 − lr·wd
    w1: f32,           // 1 − β1 (lerp weight)
    beta2: f32,
    w2: f32,           // 1 − β2
    step_size: f32,    // lr / (1 − β1^t)
    bc2_sqrt: f32,     // √(1 − β2^t)
    eps: f32,
    _p3: u32,
}

@group(0) @binding(0) var<uniform> p: AdamW;
@group(0) @binding(1) var<storage, read_write> theta: array<f32>;
@group(0) @binding(2) var<storage, read> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> m: array<f32>;
@group(0) @binding(4) var<storage, read_write> v: array<f32>;

@compute @workgroup_size(256)
fn adamw(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
         @builtin(local_invocation_index) lid: u32) {
    let i = (wg.y * nwg.x + wg.x) * 256u + lid;
    if (i >= p.len) { return; }
    let g = grad[i];
    let t = theta[i] * p.decay;
    // torch's lerp with weight < 0.5: self + weight · (end − self)
    let mi = m[i] + p.w1 * (g - m[i]);
    let vi = v[i] * p.beta2 + p.w2 * g * g;
    let denom = sqrt(vi) / p.bc2_sqrt + p.eps;
    m[i] = mi;
    v[i] = vi;
    theta[i] = t + (-p.step_size) * (mi / denom);
}
