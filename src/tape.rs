//! The autodiff tape: every forward op dispatches its kernel and is recorded here with the
//! tensors its backward needs; `backward` walks the list in reverse and dispatches each op's
//! backward into the same command recording, so a whole training step is one submission.
//!
//! Every op is a plain one (a dense layer, an activation, an add, ...); its backward adds only
//! into its own arguments' gradients. Each op's forward is followed by its backward rule. A
//! computation that schedules its own fused kernels (the T-Graph head, `head::schedule`) is
//! recorded as one op, [`Tape::custom_loss`], whose backward is that schedule: fusion never
//! reaches the tape.
use crate::error::{Error, Phase, Result};
use crate::gpu::{Commands, Engine};
use crate::grad_out::GradOut;
use crate::ops::activation;
use crate::ops::attention::{self, AttentionGrads, SeqIndex};
use crate::ops::l1_loss::{self, LossInputs, LossRows};
use crate::ops::layer_norm;
use crate::ops::linear::{self, Epilogue};
use crate::ops::pair_embed;
use crate::ops::pair_gather::{self, PairIndex};
use crate::params::{LinearParam, NormParam};
use crate::tensor::Tensor;
use std::sync::Arc;

/// A value recorded on the tape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Var(usize);

/// What a loss op needs besides its prediction: the targets `[rows, 3]`, the mask `[rows, 1]`
/// and the per-sequence scales `[B, 1]` of the rows a [`LossRows`] names, the offset added to
/// every prediction's z, and the loss's weight in the total.
#[derive(Clone)]
pub struct LossSpec {
    target: Tensor,
    mask: Tensor,
    scale: Tensor,
    rows: LossRows,
    z_offset: f32,
    weight: f32,
}

impl LossSpec {
    /// The loss over `rows`, with z offset 0 and weight 1; the tensors must hold those rows
    /// (targets `[rows, 3]`, a mask of `rows` values, one scale per sequence).
    pub fn new(rows: &LossRows, target: Tensor, mask: Tensor, scale: Tensor) -> Result<LossSpec> {
        let n = rows.rows();
        if (target.rows(), target.cols()) != (n, 3) || mask.len() != n {
            return Err(Error::shape(
                "loss targets / mask rows",
                n,
                format!("{}×{} / {}", target.rows(), target.cols(), mask.len()),
            ));
        }
        if scale.len() != rows.sequences() {
            return Err(Error::shape("loss scales (one per sequence)", rows.sequences(), scale.len()));
        }
        Ok(LossSpec { target, mask, scale, rows: rows.clone(), z_offset: 0.0, weight: 1.0 })
    }

    /// Adds `z` to the z component of every prediction (1 for pair-t: the + e3 of
    /// docs/spec.md §3).
    pub fn with_z_offset(self, z: f32) -> LossSpec {
        LossSpec { z_offset: z, ..self }
    }

    /// Multiplies the gradient by `weight` (λ of `L_full = L_ori + λ·L_T-Graph`); the
    /// reported loss is not weighted.
    pub fn with_weight(self, weight: f32) -> LossSpec {
        LossSpec { weight, ..self }
    }

    /// The rows the loss covers.
    pub fn rows(&self) -> &LossRows {
        &self.rows
    }
    /// The targets, `[rows, 3]`.
    pub fn target(&self) -> &Tensor {
        &self.target
    }
    /// The mask, `[rows, 1]`.
    pub fn mask(&self) -> &Tensor {
        &self.mask
    }
    /// The per-sequence scales, `[B, 1]`.
    pub fn scale(&self) -> &Tensor {
        &self.scale
    }
    /// The offset added to every prediction's z.
    pub fn z_offset(&self) -> f32 {
        self.z_offset
    }
    /// The gradient's weight.
    pub fn weight(&self) -> f32 {
        self.weight
    }

    /// The loss kernels' view of this spec for the prediction `pred` `[rows, 3]`.
    pub(crate) fn inputs(&self, pred: &Tensor) -> LossInputs {
        LossInputs {
            pred: pred.view(),
            target: self.target.view(),
            mask: self.mask.view(),
            scale: self.scale.view(),
            z_offset: self.z_offset,
        }
    }

    /// Fails unless the spec covers the rows of a `[rows, 3]` prediction.
    pub(crate) fn check_rows(&self, rows: usize) -> Result<()> {
        if self.rows.rows() != rows {
            return Err(Error::shape("loss targets / mask rows", rows, self.rows.rows()));
        }
        Ok(())
    }
}

/// A loss computed by a schedule of its own kernels (the fused T-Graph head), recorded with
/// [`Tape::custom_loss`]: the tape calls its backward in its turn of the reverse walk.
pub trait CustomLoss {
    /// The op's name in anomaly reports.
    fn name(&self) -> &'static str;
    /// Records the backward: writes or adds (as each slot says) the gradient of every input
    /// that has a slot (one per input, in recording order; `None` where none is needed), and
    /// adds into the gradients of the parameters it uses.
    fn backward(&self, cmds: &mut Commands, inputs: &[Option<GradOut>]) -> Result<()>;
    /// Its own intermediate values in forward order, each with the anomaly to report if it
    /// is not finite (read back after submission by [`Tape::find_non_finite_async`]).
    fn intermediates(&self) -> Vec<Watched<'_>>;
}

/// A custom op's intermediate value and the error that names it when it is not finite.
pub struct Watched<'a> {
    /// The value, on the GPU.
    pub value: &'a Tensor,
    /// What [`Tape::find_non_finite_async`] returns if any of it is NaN or infinite.
    pub anomaly: Error,
}

enum Op {
    Linear { x: Var, y: Var, p: LinearParam },
    LeakyRelu { x: Var, y: Var, slope: f32 },
    Add { a: Var, b: Var, y: Var },
    PairGather { f: Var, y: Var, ix: Arc<PairIndex> },
    PairEmbed { f: Var, y: Var, p: LinearParam, ix: Arc<PairIndex> },
    Reshape { x: Var, y: Var },
    LayerNorm { x: Var, y: Var, p: NormParam, eps: f32, stats: Tensor },
    Attention { qkv: Var, y: Var, ix: Arc<SeqIndex>, heads: usize, probs: Tensor },
    L1 { pred: Var, loss: Var, spec: LossSpec },
    Custom { inputs: Vec<Var>, loss: Var, op: Box<dyn CustomLoss> },
}

impl Op {
    fn name(&self) -> &'static str {
        match self {
            Op::Linear { .. } => "linear",
            Op::LeakyRelu { .. } => "leaky_relu",
            Op::Add { .. } => "add",
            Op::PairGather { .. } => "pair_gather",
            Op::PairEmbed { .. } => "pair_embed",
            Op::Reshape { .. } => "reshape",
            Op::LayerNorm { .. } => "layer_norm",
            Op::Attention { .. } => "attention",
            Op::L1 { .. } => "l1_loss",
            Op::Custom { op, .. } => op.name(),
        }
    }

    fn inputs(&self) -> Vec<Var> {
        match self {
            Op::Linear { x, .. }
            | Op::LeakyRelu { x, .. }
            | Op::Reshape { x, .. }
            | Op::LayerNorm { x, .. } => {
                vec![*x]
            }
            Op::Add { a, b, .. } => vec![*a, *b],
            Op::PairGather { f, .. } | Op::PairEmbed { f, .. } => vec![*f],
            Op::Attention { qkv, .. } => vec![*qkv],
            Op::L1 { pred, .. } => vec![*pred],
            Op::Custom { inputs, .. } => inputs.clone(),
        }
    }

    fn output(&self) -> Var {
        match self {
            Op::Linear { y, .. }
            | Op::LeakyRelu { y, .. }
            | Op::Add { y, .. }
            | Op::PairGather { y, .. }
            | Op::PairEmbed { y, .. }
            | Op::Reshape { y, .. }
            | Op::LayerNorm { y, .. }
            | Op::Attention { y, .. } => *y,
            Op::L1 { loss, .. } | Op::Custom { loss, .. } => *loss,
        }
    }
}

/// A recording of one forward pass (and, after `backward`, its backward pass).
pub struct Tape {
    engine: Engine,
    values: Vec<Tensor>,
    needs_grad: Vec<bool>,
    grads: Vec<Option<Tensor>>,
    ops: Vec<Op>,
}

fn same_shape(what: &str, a: &Tensor, b: &Tensor) -> Result<()> {
    if (a.rows(), a.cols()) != (b.rows(), b.cols()) {
        return Err(Error::shape(
            what,
            format!("{}×{}", a.rows(), a.cols()),
            format!("{}×{}", b.rows(), b.cols()),
        ));
    }
    Ok(())
}

impl Tape {
    /// An empty tape on `engine`.
    pub fn new(engine: &Engine) -> Tape {
        Tape {
            engine: engine.clone(),
            values: Vec::new(),
            needs_grad: Vec::new(),
            grads: Vec::new(),
            ops: Vec::new(),
        }
    }

    /// Adds an input; with `requires_grad` its gradient is available after `backward`.
    pub fn input(&mut self, t: Tensor, requires_grad: bool) -> Var {
        self.push(t, requires_grad)
    }

    fn push(&mut self, t: Tensor, needs_grad: bool) -> Var {
        self.values.push(t);
        self.needs_grad.push(needs_grad);
        self.grads.push(None);
        Var(self.values.len() - 1)
    }

    /// The value of `v`.
    pub fn value(&self, v: Var) -> &Tensor {
        &self.values[v.0]
    }

    /// How many ops are recorded (the fused T-Graph head counts as one).
    pub fn num_ops(&self) -> usize {
        self.ops.len()
    }

    /// The gradient of `v` after `backward` (None if nothing flowed into it).
    pub fn grad(&self, v: Var) -> Option<&Tensor> {
        self.grads[v.0].as_ref()
    }

    /// Seeds the gradient of `v` with `g` (same shape): `backward` then propagates it like a
    /// loss's gradient, e.g. an upstream gradient computed outside this tape.
    pub fn set_grad(&mut self, v: Var, g: Tensor) -> Result<()> {
        same_shape("seeded gradient", &self.values[v.0], &g)?;
        self.grads[v.0] = Some(g);
        Ok(())
    }

    fn new_value(&mut self, rows: usize, cols: usize, needs_grad: bool) -> Result<Var> {
        let t = Tensor::empty(&self.engine, rows, cols)?;
        Ok(self.push(t, needs_grad))
    }

    /// Where `v`'s gradient goes: a new buffer to write, or the one an earlier op wrote to
    /// add into.
    fn grad_out(&mut self, v: Var) -> Result<GradOut> {
        if let Some(g) = &self.grads[v.0] {
            return Ok(GradOut::accumulate(g.view()));
        }
        let t = &self.values[v.0];
        let g = Tensor::empty(&self.engine, t.rows(), t.cols())?;
        self.grads[v.0] = Some(g.clone());
        Ok(GradOut::write(g.view()))
    }

    /// `v`'s gradient output where it needs one.
    fn grad_out_if_needed(&mut self, v: Var) -> Result<Option<GradOut>> {
        if self.needs_grad[v.0] {
            self.grad_out(v).map(Some)
        } else {
            Ok(None)
        }
    }

    /// `dv (+)= dy` where `v` needs a gradient.
    fn pass_on(&mut self, cmds: &mut Commands, v: Var, dy: &Tensor) -> Result<()> {
        if let Some(dv) = self.grad_out_if_needed(v)? {
            activation::accumulate(cmds, &dy.view(), &dv)?;
        }
        Ok(())
    }

    // ---- ops: each forward dispatches now and records what its backward needs; its
    // ---- backward rule follows it ------------------------------------------------------

    /// `y = x Wᵀ + b`.
    pub fn linear(&mut self, cmds: &mut Commands, x: Var, p: &LinearParam) -> Result<Var> {
        let xt = self.values[x.0].clone();
        let inp = p.values.in_features();
        if xt.cols() != inp {
            return Err(Error::shape("linear input columns", inp, xt.cols()));
        }
        let y = self.new_value(xt.rows(), p.values.out_features(), true)?;
        linear::forward(cmds, &xt.view(), &p.values, &self.values[y.0].view(), &Epilogue::None)?;
        self.ops.push(Op::Linear { x, y, p: p.clone() });
        Ok(y)
    }

    /// dW += dYᵀ X, db += Σ dY, dX (+)= dY W.
    fn linear_backward(&mut self, cmds: &mut Commands, x: Var, p: &LinearParam, dy: &Tensor) -> Result<()> {
        let xt = self.values[x.0].clone();
        linear::backward_weight(cmds, &dy.view(), &xt.view(), &p.grads)?;
        if let Some(dx) = self.grad_out_if_needed(x)? {
            linear::backward_input(cmds, &dy.view(), &p.values, &dx)?;
        }
        Ok(())
    }

    /// `y = x > 0 ? x : slope·x`.
    pub fn leaky_relu(&mut self, cmds: &mut Commands, x: Var, slope: f32) -> Result<Var> {
        let xt = self.values[x.0].clone();
        let y = self.new_value(xt.rows(), xt.cols(), self.needs_grad[x.0])?;
        activation::leaky_relu(cmds, slope, &xt.view(), &self.values[y.0].view())?;
        self.ops.push(Op::LeakyRelu { x, y, slope });
        Ok(y)
    }

    /// dX (+)= dY ⊙ lrelu'(x).
    fn leaky_relu_backward(&mut self, cmds: &mut Commands, x: Var, slope: f32, dy: &Tensor) -> Result<()> {
        let xt = self.values[x.0].clone();
        if let Some(dx) = self.grad_out_if_needed(x)? {
            activation::leaky_relu_backward(cmds, slope, &xt.view(), &dy.view(), &dx)?;
        }
        Ok(())
    }

    /// `y = a + b` (the residual connection); its backward passes dY on to both.
    pub fn add(&mut self, cmds: &mut Commands, a: Var, b: Var) -> Result<Var> {
        let (at, bt) = (self.values[a.0].clone(), self.values[b.0].clone());
        same_shape("add", &at, &bt)?;
        let y = self.new_value(at.rows(), at.cols(), self.needs_grad[a.0] || self.needs_grad[b.0])?;
        activation::add(cmds, &at.view(), &bt.view(), &self.values[y.0].view())?;
        self.ops.push(Op::Add { a, b, y });
        Ok(y)
    }

    /// Naive pair rows `[f_a ; f_b]` of every row of `ix`.
    pub fn pair_gather(&mut self, cmds: &mut Commands, f: Var, ix: &Arc<PairIndex>) -> Result<Var> {
        let ft = self.values[f.0].clone();
        check_cameras(&ft, ix)?;
        let y = self.new_value(ix.rows, 2 * ft.cols(), self.needs_grad[f.0])?;
        pair_gather::gather(cmds, ix, &ft.view(), &self.values[y.0].view())?;
        self.ops.push(Op::PairGather { f, y, ix: ix.clone() });
        Ok(y)
    }

    /// dF (+)= the scatter-add of the pair rows' gradients onto their cameras.
    fn pair_gather_backward(
        &mut self,
        cmds: &mut Commands,
        f: Var,
        ix: &PairIndex,
        dy: &Tensor,
    ) -> Result<()> {
        if let Some(df) = self.grad_out_if_needed(f)? {
            pair_gather::gather_backward(cmds, ix, &dy.view(), &df)?;
        }
        Ok(())
    }

    /// The factorised first layer (docs/spec.md §3): `y[r] = W_a f_a + W_b f_b + b` with
    /// `W = [W_a | W_b]` (`p`'s weight is `[H, 2D]`); see [`pair_embed`].
    pub fn pair_embed(
        &mut self,
        cmds: &mut Commands,
        f: Var,
        p: &LinearParam,
        ix: &Arc<PairIndex>,
    ) -> Result<Var> {
        let ft = self.values[f.0].clone();
        check_cameras(&ft, ix)?;
        let y = self.new_value(ix.rows, p.values.out_features(), true)?;
        pair_embed::forward(cmds, ix, &ft.view(), &p.values, &self.values[y.0].view())?;
        self.ops.push(Op::PairEmbed { f, y, p: p.clone(), ix: ix.clone() });
        Ok(y)
    }

    /// dW, db, and dF (+)= the per-camera sums of the rows' gradients through `[W_a | W_b]`.
    fn pair_embed_backward(
        &mut self,
        cmds: &mut Commands,
        (f, p, ix): (Var, &LinearParam, &PairIndex),
        dy: &Tensor,
    ) -> Result<()> {
        let ft = self.values[f.0].clone();
        let df = self.grad_out_if_needed(f)?;
        pair_embed::backward(cmds, ix, &ft.view(), &dy.view(), p, df.as_ref())
    }

    /// LayerNorm over the columns of `x` (`[rows, d]`), as `torch.nn.LayerNorm(d, eps)`:
    /// `y = (x − mean)/sqrt(var + eps)·γ + β`; γ, β's gradients go to `p`'s parameter set.
    pub fn layer_norm(&mut self, cmds: &mut Commands, x: Var, p: &NormParam, eps: f32) -> Result<Var> {
        let xt = self.values[x.0].clone();
        let d = p.values.width();
        if xt.cols() != d {
            return Err(Error::shape("layer norm input columns", d, xt.cols()));
        }
        let stats = Tensor::empty(&self.engine, xt.rows(), 2)?;
        let y = self.new_value(xt.rows(), xt.cols(), true)?;
        layer_norm::forward(cmds, &p.values, eps, &xt.view(), &stats.view(), &self.values[y.0].view())?;
        self.ops.push(Op::LayerNorm { x, y, p: p.clone(), eps, stats });
        Ok(y)
    }

    /// dγ, dβ, and dX (+)= LayerNorm's input gradient.
    fn layer_norm_backward(
        &mut self,
        cmds: &mut Commands,
        (x, p, eps, stats): (Var, &NormParam, f32, &Tensor),
        dy: &Tensor,
    ) -> Result<()> {
        let xt = self.values[x.0].clone();
        let dx = self.grad_out_if_needed(x)?;
        layer_norm::backward(cmds, p, eps, &xt.view(), &stats.view(), &dy.view(), dx.as_ref())
    }

    /// Multi-head self-attention within each sequence of `ix`: `qkv` is `[N, 3d]` with column
    /// blocks q | k | v, the result `[N, d]` (heads concatenated, PyTorch's layout); the
    /// softmax runs over the keys of the query's own sequence, scores scaled by `1/sqrt(d/heads)`.
    pub fn attention(
        &mut self,
        cmds: &mut Commands,
        qkv: Var,
        ix: &Arc<SeqIndex>,
        heads: usize,
    ) -> Result<Var> {
        let qt = self.values[qkv.0].clone();
        if qt.rows() != ix.rows {
            return Err(Error::shape("attention input rows (cameras)", ix.rows, qt.rows()));
        }
        if !qt.cols().is_multiple_of(3) {
            return Err(Error::shape("attention input columns (q | k | v)", "a multiple of 3", qt.cols()));
        }
        let d = qt.cols() / 3;
        let probs = Tensor::empty(&self.engine, ix.probs_len(heads).max(1), 1)?;
        let y = self.new_value(qt.rows(), d, self.needs_grad[qkv.0])?;
        attention::forward(cmds, ix, heads, &qt.view(), &probs.view(), &self.values[y.0].view())?;
        self.ops.push(Op::Attention { qkv, y, ix: ix.clone(), heads, probs });
        Ok(y)
    }

    /// d(qkv) (+)= attention's input gradient.
    fn attention_backward(
        &mut self,
        cmds: &mut Commands,
        (qkv, ix, heads, probs): (Var, &SeqIndex, usize, &Tensor),
        dy: &Tensor,
    ) -> Result<()> {
        if let Some(dq) = self.grad_out_if_needed(qkv)? {
            let qt = self.values[qkv.0].clone();
            let ds = Tensor::empty(&self.engine, probs.rows(), 1)?;
            let g = AttentionGrads { dy: &dy.view(), ds: &ds.view(), dqkv: &dq };
            attention::backward(cmds, ix, heads, &qt.view(), &probs.view(), &g)?;
        }
        Ok(())
    }

    /// The same values seen as `rows × cols` (no copy), e.g. `[n, 9]` as `[3n, 3]`; its
    /// backward passes dY on as it is.
    pub fn reshape(&mut self, x: Var, rows: usize, cols: usize) -> Result<Var> {
        let xt = self.values[x.0].clone();
        if rows * cols != xt.len() {
            return Err(Error::shape("reshape", xt.len(), format!("{rows}×{cols}")));
        }
        let y = self.push(Tensor::from_pooled(xt.buffer().clone(), rows, cols), self.needs_grad[x.0]);
        self.ops.push(Op::Reshape { x, y });
        Ok(y)
    }

    /// The masked, scaled L1 loss of docs/spec.md §4; returns the loss as a `1 × 1` value.
    pub fn l1_loss(&mut self, cmds: &mut Commands, pred: Var, spec: LossSpec) -> Result<Var> {
        let pt = self.values[pred.0].clone();
        if pt.cols() != 3 {
            return Err(Error::shape("loss prediction columns", 3, pt.cols()));
        }
        spec.check_rows(pt.rows())?;
        let loss = self.new_value(1, 1, false)?;
        l1_loss::forward(cmds, spec.rows(), &spec.inputs(&pt), &self.values[loss.0].view())?;
        self.ops.push(Op::L1 { pred, loss, spec });
        Ok(loss)
    }

    /// dPred (+)= λ · the loss's gradient.
    fn l1_loss_backward(&mut self, cmds: &mut Commands, pred: Var, spec: &LossSpec) -> Result<()> {
        let pt = self.values[pred.0].clone();
        let dpred = self.grad_out(pred)?;
        l1_loss::backward(cmds, spec.rows(), &spec.inputs(&pt), spec.weight, &dpred)
    }

    /// Records a loss its caller already dispatched (`loss`, a `1 × 1` tensor) from `inputs`,
    /// with `op` as its backward: a computation that schedules its own fused kernels, such as
    /// the T-Graph head, is one op of the tape.
    pub fn custom_loss(&mut self, inputs: &[Var], loss: Tensor, op: Box<dyn CustomLoss>) -> Var {
        let loss = self.push(loss, false);
        self.ops.push(Op::Custom { inputs: inputs.to_vec(), loss, op });
        loss
    }

    /// Hands the op a gradient slot for every input that needs one.
    fn custom_backward(&mut self, cmds: &mut Commands, inputs: &[Var], op: &dyn CustomLoss) -> Result<()> {
        let mut outs = Vec::with_capacity(inputs.len());
        for &v in inputs {
            outs.push(self.grad_out_if_needed(v)?);
        }
        op.backward(cmds, &outs)
    }

    // ---- backward ----------------------------------------------------------------------

    /// Walks the tape in reverse from every recorded loss, accumulating gradients of the
    /// values that need them and of every parameter used (into the parameter sets' gradient
    /// buffers, which the caller zeroes before the step).
    pub fn backward(&mut self, cmds: &mut Commands) -> Result<()> {
        let ops = std::mem::take(&mut self.ops);
        let result = (|| {
            for op in ops.iter().rev() {
                let dy = self.grads[op.output().0].clone();
                self.backward_op(cmds, op, dy.as_ref())?;
            }
            Ok(())
        })();
        self.ops = ops;
        result
    }

    /// One op's backward rule, given its output's gradient. A loss starts the walk (its
    /// weight is the seed); any other op passes on the gradient its output received.
    fn backward_op(&mut self, cmds: &mut Commands, op: &Op, dy: Option<&Tensor>) -> Result<()> {
        match (op, dy) {
            (Op::L1 { pred, spec, .. }, _) => self.l1_loss_backward(cmds, *pred, spec),
            (Op::Custom { inputs, op, .. }, _) => self.custom_backward(cmds, inputs, op.as_ref()),
            (Op::Linear { x, p, .. }, Some(dy)) => self.linear_backward(cmds, *x, p, dy),
            (Op::LeakyRelu { x, slope, .. }, Some(dy)) => self.leaky_relu_backward(cmds, *x, *slope, dy),
            (Op::Add { a, b, .. }, Some(dy)) => {
                self.pass_on(cmds, *a, dy)?;
                self.pass_on(cmds, *b, dy)
            }
            (Op::PairGather { f, ix, .. }, Some(dy)) => self.pair_gather_backward(cmds, *f, ix, dy),
            (Op::PairEmbed { f, p, ix, .. }, Some(dy)) => self.pair_embed_backward(cmds, (*f, p, ix), dy),
            (Op::Reshape { x, .. }, Some(dy)) => self.pass_on(cmds, *x, dy),
            (Op::LayerNorm { x, p, eps, stats, .. }, Some(dy)) => {
                self.layer_norm_backward(cmds, (*x, p, *eps, stats), dy)
            }
            (Op::Attention { qkv, ix, heads, probs, .. }, Some(dy)) => {
                self.attention_backward(cmds, (*qkv, ix, *heads, probs), dy)
            }
            // No gradient reached this op's output: nothing to pass on.
            (_, None) => Ok(()),
        }
    }

    /// Reads every recorded value and gradient back (after submission) and names the first
    /// op whose output is not finite: the forward outputs in order (a custom op's own
    /// intermediates first), then the gradients in the order backward produced them. For
    /// anomaly detection; it stalls the queue. Native only: [`Tape::find_non_finite_async`].
    #[cfg(not(target_arch = "wasm32"))]
    pub fn find_non_finite(&self) -> Result<Option<Error>> {
        crate::gpu::wait::block_on(self.find_non_finite_async())
    }

    /// [`Tape::find_non_finite`] as a future.
    pub async fn find_non_finite_async(&self) -> Result<Option<Error>> {
        for op in &self.ops {
            if let Op::Custom { op, .. } = op {
                for w in op.intermediates() {
                    if has_non_finite(&w.value.to_host_async(&self.engine).await?) {
                        return Ok(Some(w.anomaly));
                    }
                }
            }
            let y = op.output();
            if has_non_finite(&self.values[y.0].to_host_async(&self.engine).await?) {
                return Ok(Some(Error::Anomaly {
                    op: op.name().into(),
                    tensor: format!("value #{}", y.0),
                    phase: Phase::Forward,
                }));
            }
        }
        for op in self.ops.iter().rev() {
            for v in op.inputs() {
                if let Some(g) = &self.grads[v.0] {
                    if has_non_finite(&g.to_host_async(&self.engine).await?) {
                        return Ok(Some(Error::Anomaly {
                            op: format!("{} (backward)", op.name()),
                            tensor: format!("gradient of value #{}", v.0),
                            phase: Phase::Backward,
                        }));
                    }
                }
            }
        }
        Ok(None)
    }
}

/// Whether any of `v` is NaN or infinite.
pub(crate) fn has_non_finite(v: &[f32]) -> bool {
    v.iter().any(|x| !x.is_finite())
}

fn check_cameras(f: &Tensor, ix: &PairIndex) -> Result<()> {
    if f.rows() != ix.cameras {
        return Err(Error::shape("feature rows (cameras)", ix.cameras, f.rows()));
    }
    Ok(())
}
