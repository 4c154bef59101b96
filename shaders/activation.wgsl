// Element-wise ops of the head: LeakyReLU (PyTorch: x > 0 ? x : slope·x, so x = 0 takes
// the slope branch), its backward, and the adds used by the residual block and by gradient
// accumulation. Large tensors use a 2-D grid: idx = (gid.y · groups_x + gid.x) · 256 + lane.

struct Elt {
    len: u32, flags: u32, slope: f32, _p0: u32,   // flags: 1 = accumulate into the output
}

@group(0) @binding(0) var<uniform> p: Elt;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> y_in: array<f32>;
@group(0) @binding(3) var<storage, read_write> out: array<f32>;

fn index(wg: vec3<u32>, nwg: vec3<u32>, lid: u32) -> u32 {
    return (wg.y * nwg.x + wg.x) * 256u + lid;
}

fn store(i: u32, v: f32) {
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
    let v = x[i];
    store(i, select(p.slope * v, v, v > 0.0));
}

// out (+)= dy · lrelu'(x), with x the forward input and dy in y_in.
@compute @workgroup_size(256)
fn leaky_relu_backward(@builtin(workgroup_id) wg: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>,
                       @builtin(local_invocation_index) lid: u32) {
    let i = index(wg, nwg, lid);
    if (i >= p.len) { return; }
    store(i, select(p.slope, 1.0, x[i] > 0.0) * y_in[i]);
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
