//! The fused head step as an explicit schedule: [`FusedHead::head_forward`] calls the dense
//! layers with their epilogues in written order, [`FusedHead::head_backward`] their backward
//! in reverse — one comment line per call with its buffers and shapes (R pair rows of the
//! chunk, N cameras, D features, H1, H2).
//!
//! Every leaky ReLU lives in the epilogue of the kernel before it, its derivative in the dX
//! epilogue of the layer that reads it (read from the activation's output, exact for
//! slope ≥ 0); the residual add sits in block2.3's epilogue; decode, `+ e3` and loss are one
//! kernel ([`decode_loss`]) unless `fused_decode` is off. The schedule does the float
//! operations of the plain tape ops that `TGraphHead::set_fused(false)` records, in the same
//! order, so both agree bitwise, but for the fused decode + loss, which sums in another order
//! (tests/fused.rs). On a tape the whole schedule is one op ([`record_loss`]).
use super::LAYER_NAMES;
use crate::error::{Error, Phase, Result};
use crate::gpu::{Commands, Engine};
use crate::grad_out::GradOut;
use crate::ops::decode_loss::{self, DecodeInputs, DecodeWeight};
use crate::ops::l1_loss;
use crate::ops::linear::{self, ActGrad, Epilogue};
use crate::ops::pair_embed;
use crate::ops::pair_gather::{self, PairIndex};
use crate::params::{LinearParam, ParamSet};
use crate::tape::{CustomLoss, LossSpec, Tape, Var, Watched};
use crate::tensor::Tensor;
use std::sync::Arc;

/// The head's six layers (in the parameter set's buffers) and what a step over the rows of
/// `ix` needs to run the schedule.
pub(crate) struct FusedHead {
    pub engine: Engine,
    /// embed_feature, block1.1, block1.3, block2.1, block2.3, decode.1.
    pub layers: [LinearParam; 6],
    pub ix: Arc<PairIndex>,
    /// The leaky ReLUs' slope (≥ 0: the derivatives are read from the outputs' signs).
    pub slope: f32,
    /// The factorised first layer, else the naive pair rows.
    pub factorized: bool,
}

/// What the forward keeps for the backward; `[rows, cols]` each.
pub(crate) struct Activations {
    /// `[N, D]` the camera features.
    f: Tensor,
    /// `[R, 2D]` the naive first layer's pair rows `[f_a ; f_b]` (not factorised only).
    pairs: Option<Tensor>,
    /// `[R, H1]` lrelu(embed_feature).
    e: Tensor,
    /// `[R, H1]` lrelu(block1.1).
    a1: Tensor,
    /// `[R, H2]` block1.3, the residual.
    h: Tensor,
    /// `[R, H2]` lrelu(h).
    a2: Tensor,
    /// `[R, H2]` lrelu(block2.1).
    a3: Tensor,
    /// `[R, H2]` lrelu(block2.3 + h), the decode's input.
    y: Tensor,
}

/// The decode layer and the loss as the forward left them for the backward.
pub(crate) enum Decode {
    /// Decode, `+ e3` and loss in one pass: its forward already produced `dy` `[R, H2]`, the
    /// gradient w.r.t. block2.3's pre-activation, and the dW / db partials `part` (element 0
    /// is the loss).
    Fused { dy: Tensor, part: Tensor },
    /// The decode layer's output `[R, 3]`, then the L1 loss.
    Separate { pred: Tensor },
}

impl FusedHead {
    /// The six layers of `params`, in [`LAYER_NAMES`] order.
    pub fn layers(params: &ParamSet) -> Result<[LinearParam; 6]> {
        let [l0, l1, l2, l3, l4, l5] = LAYER_NAMES.map(|n| params.linear(n));
        Ok([l0?, l1?, l2?, l3?, l4?, l5?])
    }

    fn empty(&self, rows: usize, cols: usize) -> Result<Tensor> {
        Tensor::empty(&self.engine, rows, cols)
    }

    /// `y = x Wᵀ + b` with `epi` applied, into a fresh `[rows of x, out]` tensor.
    fn dense(&self, cmds: &mut Commands, x: &Tensor, p: &LinearParam, epi: &Epilogue) -> Result<Tensor> {
        let y = self.empty(x.rows(), p.values.out_features())?;
        linear::forward(cmds, &x.view(), &p.values, &y.view(), epi)?;
        Ok(y)
    }

    /// dW += dYᵀ X and db += Σ dY of layer `p` with input `x`.
    fn dense_dw(&self, cmds: &mut Commands, dy: &Tensor, x: &Tensor, p: &LinearParam) -> Result<()> {
        linear::backward_weight(cmds, &dy.view(), &x.view(), &p.grads)
    }

    /// dZ = (dY W) ⊙ lrelu'(x) (+ res) for a layer whose input `x` is a leaky ReLU's output:
    /// the gradient w.r.t. the activation's input, into a fresh tensor shaped like `x`.
    fn dense_dx_act(
        &self,
        cmds: &mut Commands,
        dy: &Tensor,
        p: &LinearParam,
        x: &Tensor,
        res: Option<&Tensor>,
    ) -> Result<Tensor> {
        let dz = self.empty(x.rows(), x.cols())?;
        let res = res.map(Tensor::view);
        let act = ActGrad { slope: self.slope, gate: &x.view(), res: res.as_ref() };
        linear::backward_input_act(cmds, &dy.view(), &p.values, &dz.view(), &act)?;
        Ok(dz)
    }

    /// The forward up to the decode's input, for camera features `f` `[N, D]`.
    pub fn head_forward(&self, cmds: &mut Commands, f: &Tensor) -> Result<Activations> {
        let [l0, l1, l2, l3, l4, _] = &self.layers;
        let (slope, ix) = (self.slope, &self.ix);
        if f.rows() != ix.cameras {
            return Err(Error::shape("feature rows (cameras)", ix.cameras, f.rows()));
        }
        let act = Epilogue::LeakyRelu(slope);
        let (pairs, e) = if self.factorized {
            // e [R, H1] = lrelu(W_a f_a + W_b f_b + b): per-camera products, gather-add + act
            let e = self.empty(ix.rows, l0.values.out_features())?;
            pair_embed::forward_act(cmds, ix, &f.view(), &l0.values, &e.view(), Some(slope))?;
            (None, e)
        } else {
            // pairs [R, 2D] = [f_a ; f_b]
            let pairs = self.empty(ix.rows, 2 * f.cols())?;
            pair_gather::gather(cmds, ix, &f.view(), &pairs.view())?;
            // e [R, H1] = lrelu(pairs [R, 2D] · W0ᵀ [2D, H1] + b0)
            let e = self.dense(cmds, &pairs, l0, &act)?;
            (Some(pairs), e)
        };
        // a1 [R, H1] = lrelu(e [R, H1] · W1ᵀ [H1, H1] + b1)
        let a1 = self.dense(cmds, &e, l1, &act)?;
        // h [R, H2] = a1 [R, H1] · W2ᵀ [H1, H2] + b2, and a2 [R, H2] = lrelu(h), one kernel
        let h2 = l2.values.out_features();
        let (h, a2) = (self.empty(a1.rows(), h2)?, self.empty(a1.rows(), h2)?);
        linear::forward(
            cmds,
            &a1.view(),
            &l2.values,
            &h.view(),
            &Epilogue::DualLeakyRelu { slope, act: &a2.view() },
        )?;
        // a3 [R, H2] = lrelu(a2 [R, H2] · W3ᵀ [H2, H2] + b3)
        let a3 = self.dense(cmds, &a2, l3, &act)?;
        // y [R, H2] = lrelu(a3 [R, H2] · W4ᵀ [H2, H2] + b4 + h [R, H2])
        let y = self.dense(cmds, &a3, l4, &Epilogue::ResidualLeakyRelu { slope, res: &h.view() })?;
        Ok(Activations { f: f.clone(), pairs, e, a1, h, a2, a3, y })
    }

    fn decode_weight(&self) -> DecodeWeight {
        // y is already activated (block2.3's epilogue); the kernel still masks dY by lrelu'.
        DecodeWeight { layer: self.layers[5].values.clone(), slope: self.slope, input_activated: true }
    }

    /// The predictions `[R, 3]` of the rows, with the `+ e3` of pair-t (`z_offset`) where the
    /// decode is the fused kernel's (`true` returned), else without it.
    pub fn predict(
        &self,
        cmds: &mut Commands,
        a: &Activations,
        z_offset: f32,
        fused_decode: bool,
    ) -> Result<(Tensor, bool)> {
        let y = &a.y;
        if fused_decode {
            // pred [R, 3] = y [R, H2] · W5ᵀ [H2, 3] + b5 + z·e3
            let pred = self.empty(y.rows(), 3)?;
            decode_loss::predict(cmds, &y.view(), &self.decode_weight(), z_offset, &pred.view())?;
            return Ok((pred, true));
        }
        // pred [R, 3] = y [R, H2] · W5ᵀ [H2, 3] + b5
        Ok((self.dense(cmds, y, &self.layers[5], &Epilogue::None)?, false))
    }

    /// The loss `[1, 1]` of the rows (`spec` holds their targets), and what its backward needs.
    pub fn loss_forward(
        &self,
        cmds: &mut Commands,
        a: &Activations,
        spec: &LossSpec,
        fused_decode: bool,
    ) -> Result<(Tensor, Decode)> {
        let y = &a.y;
        spec.check_rows(y.rows())?;
        if fused_decode {
            // loss [1], dy [R, H2], part = decode_l1(y [R, H2], W5 [3, H2], b5, targets [R, 3])
            let dy = self.empty(y.rows(), y.cols())?;
            let part = self.empty(decode_loss::partials_len(y.rows(), y.cols()), 1)?;
            let inputs = DecodeInputs {
                h: y.view(),
                target: spec.target().view(),
                mask: spec.mask().view(),
                scale: spec.scale().view(),
                z_offset: spec.z_offset(),
            };
            let wt = self.decode_weight();
            decode_loss::forward(cmds, spec.rows(), &inputs, &wt, spec.weight(), &dy.view(), &part.view())?;
            // The loss is element 0 of the partials (the value shares their buffer).
            let loss = Tensor::from_pooled(part.buffer().clone(), 1, 1);
            return Ok((loss, Decode::Fused { dy, part }));
        }
        // pred [R, 3] = y [R, H2] · W5ᵀ [H2, 3] + b5
        let pred = self.dense(cmds, y, &self.layers[5], &Epilogue::None)?;
        // loss [1] = L1(pred [R, 3], targets [R, 3])
        let loss = self.empty(1, 1)?;
        l1_loss::forward(cmds, spec.rows(), &spec.inputs(&pred), &loss.view())?;
        Ok((loss, Decode::Separate { pred }))
    }

    /// The backward of the loss: every layer's dW and db into the parameter set's gradients,
    /// and dL/dF into `df` where given.
    pub fn head_backward(
        &self,
        cmds: &mut Commands,
        a: &Activations,
        decode: &Decode,
        spec: &LossSpec,
        df: Option<&GradOut>,
    ) -> Result<()> {
        let [l0, l1, l2, l3, l4, l5] = &self.layers;
        let dz4 = match decode {
            Decode::Fused { dy, part } => {
                // dW5, db5 [3, H2 + 1] += Σ part (the kernel's per-workgroup partial sums)
                decode_loss::backward(cmds, dy.rows(), &part.view(), &l5.grads)?;
                dy.clone()
            }
            Decode::Separate { pred } => {
                // dpred [R, 3] = λ · dL1/dpred
                let dpred = self.empty(pred.rows(), 3)?;
                let out = GradOut::write(dpred.view());
                l1_loss::backward(cmds, spec.rows(), &spec.inputs(pred), spec.weight(), &out)?;
                // dW5 [3, H2] += dpredᵀ · y, db5 += Σ dpred
                self.dense_dw(cmds, &dpred, &a.y, l5)?;
                // dz4 [R, H2] = (dpred [R, 3] · W5 [3, H2]) ⊙ lrelu'(y)
                self.dense_dx_act(cmds, &dpred, l5, &a.y, None)?
            }
        };
        // dW4 [H2, H2] += dz4ᵀ · a3, db4 += Σ dz4
        self.dense_dw(cmds, &dz4, &a.a3, l4)?;
        // dz3 [R, H2] = (dz4 · W4) ⊙ lrelu'(a3)
        let dz3 = self.dense_dx_act(cmds, &dz4, l4, &a.a3, None)?;
        // dW3 [H2, H2] += dz3ᵀ · a2, db3 += Σ dz3
        self.dense_dw(cmds, &dz3, &a.a2, l3)?;
        // dh [R, H2] = (dz3 · W3) ⊙ lrelu'(a2) + dz4 (the residual's share)
        let dh = self.dense_dx_act(cmds, &dz3, l3, &a.a2, Some(&dz4))?;
        // dW2 [H2, H1] += dhᵀ · a1, db2 += Σ dh
        self.dense_dw(cmds, &dh, &a.a1, l2)?;
        // dz1 [R, H1] = (dh · W2) ⊙ lrelu'(a1)
        let dz1 = self.dense_dx_act(cmds, &dh, l2, &a.a1, None)?;
        // dW1 [H1, H1] += dz1ᵀ · e, db1 += Σ dz1
        self.dense_dw(cmds, &dz1, &a.e, l1)?;
        // de [R, H1] = (dz1 · W1) ⊙ lrelu'(e)
        let de = self.dense_dx_act(cmds, &dz1, l1, &a.e, None)?;
        let f = &a.f;
        match &a.pairs {
            None => {
                // dW0 [H1, 2D], db0 += the per-camera sums of de; dF [N, D] (+)= dA W_a + dB W_b
                pair_embed::backward(cmds, &self.ix, &f.view(), &de.view(), l0, df)
            }
            Some(pairs) => {
                // dW0 [H1, 2D] += deᵀ · pairs, db0 += Σ de
                self.dense_dw(cmds, &de, pairs, l0)?;
                let Some(df) = df else { return Ok(()) };
                // dpairs [R, 2D] = de · W0
                let dpairs = self.empty(pairs.rows(), pairs.cols())?;
                linear::backward_input(cmds, &de.view(), &l0.values, &GradOut::write(dpairs.view()))?;
                // dF [N, D] (+)= the scatter-add of dpairs onto the cameras
                pair_gather::gather_backward(cmds, &self.ix, &dpairs.view(), df)
            }
        }
    }
}

/// The fused head's loss as one tape op: its backward is [`FusedHead::head_backward`].
struct HeadLoss {
    head: FusedHead,
    acts: Activations,
    decode: Decode,
    spec: LossSpec,
}

impl CustomLoss for HeadLoss {
    fn name(&self) -> &'static str {
        "t-graph head"
    }

    fn backward(&self, cmds: &mut Commands, inputs: &[Option<GradOut>]) -> Result<()> {
        let df = inputs.first().and_then(|s| s.as_ref());
        self.head.head_backward(cmds, &self.acts, &self.decode, &self.spec, df)
    }

    fn intermediates(&self) -> Vec<Watched<'_>> {
        let a = &self.acts;
        let first = if self.head.factorized { "pair_embed + leaky_relu" } else { "linear + leaky_relu" };
        let values = [
            (a.pairs.as_ref(), "pair_gather", "pair rows"),
            (Some(&a.e), first, LAYER_NAMES[0]),
            (Some(&a.a1), "linear + leaky_relu", LAYER_NAMES[1]),
            (Some(&a.h), "linear", LAYER_NAMES[2]),
            (Some(&a.a2), "leaky_relu", LAYER_NAMES[2]),
            (Some(&a.a3), "linear + leaky_relu", LAYER_NAMES[3]),
            (Some(&a.y), "linear + add + leaky_relu", LAYER_NAMES[4]),
        ];
        values
            .into_iter()
            .filter_map(|(t, op, layer)| {
                Some(Watched {
                    value: t?,
                    anomaly: Error::Anomaly {
                        op: format!("{op} (fused head)"),
                        tensor: format!("output of {layer}"),
                        phase: Phase::Forward,
                    },
                })
            })
            .collect()
    }
}

/// Runs the schedule's forward and loss for features `f` (a tape value `[N, D]`) and records
/// them on `tape` as one op whose backward is the schedule's; returns the loss (`1 × 1`).
pub(crate) fn record_loss(
    tape: &mut Tape,
    cmds: &mut Commands,
    head: FusedHead,
    f: Var,
    spec: LossSpec,
    fused_decode: bool,
) -> Result<Var> {
    let acts = head.head_forward(cmds, tape.value(f))?;
    let (loss, decode) = head.loss_forward(cmds, &acts, &spec, fused_decode)?;
    Ok(tape.custom_loss(&[f], loss, Box::new(HeadLoss { head, acts, decode, spec })))
}
