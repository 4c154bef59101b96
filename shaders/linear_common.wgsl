// Dense layers: C (+)= A·B (+ bias) over strided views, so that one kernel serves
//   forward  Y  = X Wᵀ + b   (B = Wᵀ: b_rs = 1, b_cs = ldw)
//   backward dX = dY W        (B = W:  b_rs = ldw, b_cs = 1)
//            dW = dYᵀ X       (A = dYᵀ: a_rs = 1, a_cs = ldy)
// Views into a flat parameter buffer are element offsets plus strides, so the factorised
// first layer can use the two halves [W_a | W_b] of embed_feature.weight in place.
// This part (the parameters, bindings and epilogues) is shared by the strided module
// (shaders/linear.wgsl) and the workgroup-tiled ones (shaders/linear_tiled.wgsl).
// Fused epilogues (so that no element-wise pass follows a dense layer), by the flags bits of
// the prelude (shaders/prelude.rs; ACCUMULATE into C and BIAS are the other two):
//   ACT: leaky ReLU of the result, y = lrelu(v) (a forward LinearAct);
//   GATE: the result times lrelu'(g) with g the gate read through the bias binding at C's
//         index (dX of a layer whose input was a LinearAct's output: lrelu' from the output's
//         sign is exact for slope ≥ 0). The host never combines GATE with ACCUMULATE or BIAS.
//   RESIDUAL: the residual, read through the bias binding at C's index, added to the result
//         before ACT's leaky ReLU (the residual block's last layer); the bias is then read
//         through the B binding (the weights' buffer). Never with ACCUMULATE.
//   DUAL: besides C, the leaky ReLU of the result written to aux at C's index (a layer whose
//         output feeds both a residual and an activation: block1.3). Never with ACCUMULATE,
//         ACT or RESIDUAL.
//   ADD_AUX: aux, read at C's index, added to the result after GATE's derivative (the dX of
//         block2.1 adds the residual's share of the same gradient). Never with ACCUMULATE.

struct Gemm {
    m: u32, n: u32, k: u32, flags: u32,      // flags: the prelude's ACCUMULATE, BIAS and epilogue bits
    a_off: u32, a_rs: u32, a_cs: u32, bias_off: u32,
    b_off: u32, b_rs: u32, b_cs: u32, slope: f32,
    c_off: u32, c_rs: u32, k_split: u32, splits: u32,
}
// k_split: the reduction steps of one split-K slice (0: no split; the tiled kernels then
// write raw partial sums, slice z at rows z·m.. of C); splits: the slices `split_sum` adds.

@group(0) @binding(0) var<uniform> p: Gemm;
// Bindings 1 and 2 (A and B) are declared by shaders/linear_ab.wgsl (f32 elements) or
// shaders/linear_ab_vec4.wgsl (vec4 elements, for the tiled kernels' vec4 loads).
// Binding 3, the side binding: the bias; or, with RESIDUAL, the residual, with GATE the gate,
// each read at C's index (a product with a residual reads its bias through B's binding).
@group(0) @binding(3) var<storage, read> side: array<f32>;
@group(0) @binding(4) var<storage, read_write> c: array<f32>;
@group(0) @binding(5) var<storage, read_write> aux: array<f32>;

// The bias element at i: through the side binding, or with a residual there (RESIDUAL)
// through the B binding.
fn bias_at(i: u32) -> f32 {
    if ((p.flags & RESIDUAL) != 0u) {
        return b_at(i);
    }
    return side[i];
}

// The epilogue's operands at C index idx, each by its name (shaders/prelude.rs's Operand).
fn residual_at(idx: u32) -> f32 { return side[idx]; }
fn gate_at(idx: u32) -> f32 { return side[idx]; }
fn added_grad_at(idx: u32) -> f32 { return aux[idx]; }

// `epilogue(v, idx)` and `store(v, idx)` follow, generated from shaders/prelude.rs's
// EPILOGUE_STEPS (build.rs: $OUT_DIR/linear_epilogue.wgsl).
