// Element-wise ops of the head: LeakyReLU (the prelude's lrelu, shaders/prelude.rs), its
// backward, and the adds used by the residual block and by gradient accumulation. Each
// invocation handles one vec4: on CPU implementations every buffer access is a loop over the
// SIMD lanes, so fewer, wider accesses pay. `len` counts vec4s (the host
// passes ceil(elements / 4) and dispatches that many invocations); a tensor whose length is
// not a multiple of 4 computes its last vec4 into the bindings' padding, which the host
// checks they cover. Large tensors use a 2-D grid: idx = (wg.y · groups_x + wg.x) · 256 + lane.

struct Elt {
    len: u32, flags: u32, slope: f32, _p0: u32,   // len in vec4s; flags: 1 = accumulate into the output
}

@group(0) @binding(0) var<uniform> p: Elt;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> y_in: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read_write> out: array<vec4<f32>>;

fn index(wg: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wg.y * nwg.x + wg.x) * 256u + lid;
}

fn store(i: u32, v: vec4<f32>) {
    if ((p.flags & 1u) != 0u) {
        out[i] = out[i] + v;
    } else {
        out[i] = v;
    }
}

// out = lrelu(x); y_in unused.
@compute @workgroup_size(256)
fn leaky_relu(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let i = index(wg, nwg, lid);
    if (i >= p.len) { return; }
    store(i, lrelu4(x[i], p.slope));
}

// out (+)= dy · lrelu'(x), with x the forward input and dy in y_in.
@compute @workgroup_size(256)
fn leaky_relu_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                       @builtin(local_invocation_index) lid: u32) {
    let i = index(wg, nwg, lid);
    if (i >= p.len) { return; }
    store(i, dlrelu4(x[i], p.slope) * y_in[i]);
}

// out (+)= x + y_in.
@compute @workgroup_size(256)
fn add(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
       @builtin(local_invocation_index) lid: u32) {
    let i = index(wg, nwg, lid);
    if (i >= p.len) { return; }
    store(i, x[i] + y_in[i]);
}

// out (+)= x; y_in unused. Copies a gradient or adds it into an existing one.
@compute @workgroup_size(256)
fn accumulate(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
              @builtin(local_invocation_index) lid: u32) {
    let i = index(wg, nwg, lid);
    if (i >= p.len) { return; }
    store(i, x[i]);
}
