//! The autodiff tape: every forward op dispatches its kernel and is recorded here with the
//! tensors its backward needs; `backward` walks the list in reverse and dispatches each op's
//! backward into the same command recording, so a whole training step is one submission.
use crate::error::{Error, Phase, Result};
use crate::gpu::{Binding, Commands, Engine};
use crate::ops::attention::{self, SeqIndex};
use crate::ops::decode_loss::{self, DecodeInputs, DecodeWeight};
use crate::ops::l1_loss::{self, LossInputs, LossRows};
use crate::ops::layer_norm;
use crate::ops::linear;
use crate::ops::pair_embed::{self, EmbedWeight};
use crate::ops::pair_gather::{self, PairIndex};
use crate::ops::{activation, View};
use crate::params::{LinearParam, NormParam};
use crate::tensor::Tensor;
use std::sync::Arc;

/// A value recorded on the tape.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Var(usize);

/// What a loss op needs besides its prediction: targets, mask, per-sequence scales and the
/// offsets buffer holding its row offsets.
#[derive(Clone)]
pub struct LossSpec {
    pub target: Tensor,
    pub mask: Tensor,
    pub scale: Tensor,
    pub offs: Binding,
    pub row_base: usize,
    pub sequences: usize,
    /// Global row of the prediction's first row (non-zero for a chunk of a large batch).
    pub row_start: usize,
    pub z_offset: f32,
    /// Multiplies the gradient (λ of `L_full = L_ori + λ·L_T-Graph`); the reported loss is
    /// not weighted.
    pub weight: f32,
}

impl LossSpec {
    /// Where the loss kernels find the sequences of `rows` prediction rows.
    fn rows(&self, rows: usize) -> LossRows {
        LossRows {
            offs: self.offs.clone(),
            row_base: self.row_base,
            sequences: self.sequences,
            rows,
            row_start: self.row_start,
            scale: self.scale.binding(),
        }
    }

    /// The loss kernels' view of this spec for prediction `pred`.
    fn bind(&self, pred: &Tensor) -> (LossRows, LossInputs) {
        let rows = self.rows(pred.rows);
        let inputs = LossInputs {
            pred: pred.binding(),
            target: self.target.binding(),
            mask: self.mask.binding(),
            z_offset: self.z_offset,
        };
        (rows, inputs)
    }
}

enum Op {
    Linear {
        x: Var,
        y: Var,
        p: LinearParam,
    },
    /// `y = lrelu(x Wᵀ + b)` in one kernel (slope ≥ 0).
    LinearAct {
        x: Var,
        y: Var,
        p: LinearParam,
        slope: f32,
    },
    LeakyRelu {
        x: Var,
        y: Var,
        slope: f32,
    },
    Add {
        a: Var,
        b: Var,
        y: Var,
    },
    PairGather {
        f: Var,
        y: Var,
        ix: Arc<PairIndex>,
    },
    /// With `slope`, `y = lrelu(embed(f))` (the activation in the gather-add's epilogue).
    PairEmbed {
        f: Var,
        y: Var,
        p: LinearParam,
        ix: Arc<PairIndex>,
        slope: Option<f32>,
    },
    /// `h = x Wᵀ + b` and `a = lrelu(h)` in one kernel (slope ≥ 0): a layer read both as it
    /// is and through its activation.
    LinearDualAct {
        x: Var,
        h: Var,
        a: Var,
        p: LinearParam,
        slope: f32,
    },
    /// `y = lrelu(x Wᵀ + b + res)` in one kernel (the residual block's last layer, slope ≥ 0).
    LinearResAct {
        x: Var,
        res: Var,
        y: Var,
        p: LinearParam,
        slope: f32,
    },
    L1 {
        pred: Var,
        loss: Var,
        spec: LossSpec,
    },
    /// The decode layer `lrelu(x) Wᵀ + b` and the L1 loss in one pass: its forward already
    /// produced dL/dx (`dx`) and the dW / db partials (`part`, whose element 0 is the loss).
    /// With `activated`, `x` is a fused activation's output (`lrelu` already applied) and
    /// `dx` is the gradient w.r.t. its pre-activation.
    DecodeL1 {
        x: Var,
        loss: Var,
        p: LinearParam,
        slope: f32,
        activated: bool,
        dx: Tensor,
        part: Tensor,
    },
    Reshape {
        x: Var,
        y: Var,
    },
    LayerNorm {
        x: Var,
        y: Var,
        p: NormParam,
        eps: f32,
        stats: Tensor,
    },
    Attention {
        qkv: Var,
        y: Var,
        ix: Arc<SeqIndex>,
        heads: usize,
        probs: Tensor,
    },
}

impl Op {
    fn name(&self) -> &'static str {
        match self {
            Op::Linear { .. } => "linear",
            Op::LinearAct { .. } => "linear_act",
            Op::LinearResAct { .. } => "linear_res_act",
            Op::LinearDualAct { .. } => "linear_dual_act",
            Op::LeakyRelu { .. } => "leaky_relu",
            Op::Add { .. } => "add",
            Op::PairGather { .. } => "pair_gather",
            Op::PairEmbed { .. } => "pair_embed",
            Op::L1 { .. } => "l1_loss",
            Op::DecodeL1 { .. } => "decode_l1_loss",
            Op::Reshape { .. } => "reshape",
            Op::LayerNorm { .. } => "layer_norm",
            Op::Attention { .. } => "attention",
        }
    }
    fn output(&self) -> Var {
        match self {
            Op::Linear { y, .. }
            | Op::LinearAct { y, .. }
            | Op::LinearResAct { y, .. }
            | Op::LinearDualAct { h: y, .. }
            | Op::LeakyRelu { y, .. }
            | Op::Add { y, .. }
            | Op::PairGather { y, .. }
            | Op::PairEmbed { y, .. }
            | Op::Reshape { y, .. }
            | Op::LayerNorm { y, .. }
            | Op::Attention { y, .. } => *y,
            Op::L1 { loss, .. } | Op::DecodeL1 { loss, .. } => *loss,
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
    /// How many recorded ops read each value.
    uses: Vec<usize>,
    /// The slope of the leaky ReLU that produced a value in a fused `linear_act`.
    act: Vec<Option<f32>>,
    /// The gradient stored for the value is already w.r.t. its activation's input (the
    /// derivative was applied in the consumer's dX epilogue).
    pre_act: Vec<bool>,
    /// For the activated output of a [`Tape::linear_dual_act`], the layer's other output
    /// (the activation's input, also on the tape): where a fused dX puts its gradient.
    act_input: Vec<Option<Var>>,
}

/// A fused activation's derivative is read from its output's sign, exact only for slope ≥ 0.
fn fused_slope(op: &str, slope: f32) -> Result<()> {
    if slope.is_nan() || slope < 0.0 {
        return Err(Error::InvalidInput(format!("{op}: a fused leaky ReLU needs a slope ≥ 0, got {slope}")));
    }
    Ok(())
}

fn rows_view(t: &Tensor) -> View {
    View::rows(&t.buf, 0, t.cols)
}

impl Tape {
    pub fn new(engine: &Engine) -> Tape {
        Tape {
            engine: engine.clone(),
            values: Vec::new(),
            needs_grad: Vec::new(),
            grads: Vec::new(),
            ops: Vec::new(),
            uses: Vec::new(),
            act: Vec::new(),
            pre_act: Vec::new(),
            act_input: Vec::new(),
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
        self.uses.push(0);
        self.act.push(None);
        self.pre_act.push(false);
        self.act_input.push(None);
        Var(self.values.len() - 1)
    }

    pub fn value(&self, v: Var) -> &Tensor {
        &self.values[v.0]
    }

    /// The gradient of `v` after `backward` (None if nothing flowed into it). For the output
    /// of a [`Tape::linear_act`] read only by one dense layer, this is the gradient w.r.t. the
    /// activation's input (the fused backward never forms the other); for the activated
    /// output of a [`Tape::linear_dual_act`] read only by one dense layer, None: its share is
    /// in the other output's gradient.
    pub fn grad(&self, v: Var) -> Option<&Tensor> {
        self.grads[v.0].as_ref()
    }

    /// Seeds the gradient of `v` with `g` (same shape): `backward` then propagates it like a
    /// loss's gradient, e.g. an upstream gradient computed outside this tape.
    pub fn set_grad(&mut self, v: Var, g: Tensor) -> Result<()> {
        let t = &self.values[v.0];
        if (g.rows, g.cols) != (t.rows, t.cols) {
            return Err(Error::shape(
                "seeded gradient",
                format!("{}×{}", t.rows, t.cols),
                format!("{}×{}", g.rows, g.cols),
            ));
        }
        self.grads[v.0] = Some(g);
        Ok(())
    }

    fn new_value(&mut self, rows: usize, cols: usize, needs_grad: bool) -> Result<Var> {
        let t = Tensor::empty(&self.engine, rows, cols)?;
        Ok(self.push(t, needs_grad))
    }

    // ---- forward ops: each dispatches now and records what its backward needs ------------

    /// `y = x Wᵀ + b`.
    pub fn linear(&mut self, cmds: &mut Commands, x: Var, p: &LinearParam) -> Result<Var> {
        let y = self.dense(cmds, x, p, None)?;
        self.ops.push(Op::Linear { x, y, p: p.clone() });
        Ok(y)
    }

    /// `y = lrelu(x Wᵀ + b)` with the activation in the dense layer's epilogue, recorded as
    /// one op; its backward applies the derivative in the dX kernel of the layer reading `y`
    /// where that is the only reader, else in its own element-wise pass. `slope ≥ 0` (the
    /// derivative is taken from the output's sign).
    pub fn linear_act(&mut self, cmds: &mut Commands, x: Var, p: &LinearParam, slope: f32) -> Result<Var> {
        fused_slope("linear_act", slope)?;
        let y = self.dense(cmds, x, p, Some(slope))?;
        self.act[y.0] = Some(slope);
        self.ops.push(Op::LinearAct { x, y, p: p.clone(), slope });
        Ok(y)
    }

    /// `y = lrelu(x Wᵀ + b + res)` in one kernel: the residual add and the activation after
    /// it in the dense layer's epilogue (`res` read at the output's index). Its backward
    /// applies the derivative like [`Tape::linear_act`]'s and passes the result to `res` too.
    pub fn linear_res_act(
        &mut self,
        cmds: &mut Commands,
        x: Var,
        res: Var,
        p: &LinearParam,
        slope: f32,
    ) -> Result<Var> {
        fused_slope("linear_res_act", slope)?;
        let (xt, rt) = (self.values[x.0].clone(), self.values[res.0].clone());
        if xt.cols != p.w.inp {
            return Err(Error::shape("linear input columns", p.w.inp, xt.cols));
        }
        if (rt.rows, rt.cols) != (xt.rows, p.w.out) {
            return Err(Error::shape(
                "residual",
                format!("{}×{}", xt.rows, p.w.out),
                format!("{}×{}", rt.rows, rt.cols),
            ));
        }
        let y = self.new_value(xt.rows, p.w.out, true)?;
        let yv = rows_view(&self.values[y.0]);
        let rv = rows_view(&rt);
        linear::forward_res_act(cmds, &rows_view(&xt), xt.rows, &p.values, p.w, p.b, &rv, slope, &yv)?;
        self.uses[x.0] += 1;
        self.uses[res.0] += 1;
        self.act[y.0] = Some(slope);
        self.ops.push(Op::LinearResAct { x, res, y, p: p.clone(), slope });
        Ok(y)
    }

    /// `h = x Wᵀ + b` and `a = lrelu(h)` from one kernel, returned as `(h, a)`: a layer whose
    /// output is read both as it is (block1.3's, by the residual) and through its activation
    /// (by block2.1). Where `a` is read by one dense layer alone, that layer's dX applies the
    /// derivative and adds the gradient `h` already has (the residual's) in its epilogue, so
    /// neither the activation nor its backward is a pass of its own. `slope ≥ 0`.
    pub fn linear_dual_act(
        &mut self,
        cmds: &mut Commands,
        x: Var,
        p: &LinearParam,
        slope: f32,
    ) -> Result<(Var, Var)> {
        fused_slope("linear_dual_act", slope)?;
        let xt = self.values[x.0].clone();
        if xt.cols != p.w.inp {
            return Err(Error::shape("linear input columns", p.w.inp, xt.cols));
        }
        let h = self.new_value(xt.rows, p.w.out, true)?;
        let a = self.new_value(xt.rows, p.w.out, true)?;
        let (hv, av) = (rows_view(&self.values[h.0]), rows_view(&self.values[a.0]));
        linear::forward_dual_act(cmds, &rows_view(&xt), xt.rows, &p.values, p.w, p.b, &hv, slope, &av)?;
        self.uses[x.0] += 1;
        self.act[a.0] = Some(slope);
        self.act_input[a.0] = Some(h);
        self.ops.push(Op::LinearDualAct { x, h, a, p: p.clone(), slope });
        Ok((h, a))
    }

    fn dense(&mut self, cmds: &mut Commands, x: Var, p: &LinearParam, slope: Option<f32>) -> Result<Var> {
        let xt = self.values[x.0].clone();
        if xt.cols != p.w.inp {
            return Err(Error::shape("linear input columns", p.w.inp, xt.cols));
        }
        let y = self.new_value(xt.rows, p.w.out, true)?;
        let yv = rows_view(&self.values[y.0]);
        linear::forward_act(cmds, &rows_view(&xt), xt.rows, &p.values, p.w, p.b, &yv, slope)?;
        self.uses[x.0] += 1;
        Ok(y)
    }

    /// `y = x > 0 ? x : slope·x`.
    pub fn leaky_relu(&mut self, cmds: &mut Commands, x: Var, slope: f32) -> Result<Var> {
        let xt = self.values[x.0].clone();
        let y = self.new_value(xt.rows, xt.cols, self.needs_grad[x.0])?;
        activation::leaky_relu(cmds, xt.len(), slope, &xt.binding(), &self.values[y.0].binding())?;
        self.uses[x.0] += 1;
        self.ops.push(Op::LeakyRelu { x, y, slope });
        Ok(y)
    }

    /// `y = a + b` (the residual connection).
    pub fn add(&mut self, cmds: &mut Commands, a: Var, b: Var) -> Result<Var> {
        let (at, bt) = (self.values[a.0].clone(), self.values[b.0].clone());
        if (at.rows, at.cols) != (bt.rows, bt.cols) {
            return Err(Error::shape(
                "add",
                format!("{}×{}", at.rows, at.cols),
                format!("{}×{}", bt.rows, bt.cols),
            ));
        }
        let y = self.new_value(at.rows, at.cols, self.needs_grad[a.0] || self.needs_grad[b.0])?;
        activation::add(cmds, at.len(), &at.binding(), &bt.binding(), &self.values[y.0].binding())?;
        self.uses[a.0] += 1;
        self.uses[b.0] += 1;
        self.ops.push(Op::Add { a, b, y });
        Ok(y)
    }

    /// Naive pair rows `[f_a ; f_b]` of every row of `ix`.
    pub fn pair_gather(&mut self, cmds: &mut Commands, f: Var, ix: &Arc<PairIndex>) -> Result<Var> {
        let ft = self.values[f.0].clone();
        check_cameras(&ft, ix)?;
        let y = self.new_value(ix.rows, 2 * ft.cols, self.needs_grad[f.0])?;
        pair_gather::gather(cmds, ix, &ft.binding(), ft.cols, &self.values[y.0].binding())?;
        self.uses[f.0] += 1;
        self.ops.push(Op::PairGather { f, y, ix: ix.clone() });
        Ok(y)
    }

    /// The factorised first layer (docs/spec.md §3), fused: `y[r] = W_a f_a + W_b f_b + b` with
    /// `W = [W_a | W_b]` (`p.w` is `[H, 2D]`); see [`pair_embed`].
    pub fn pair_embed(
        &mut self,
        cmds: &mut Commands,
        f: Var,
        p: &LinearParam,
        ix: &Arc<PairIndex>,
    ) -> Result<Var> {
        self.embed(cmds, f, p, ix, None)
    }

    /// `y = lrelu(pair_embed(f))` with the activation in the gather-add's epilogue; its
    /// derivative is applied in the dX kernel of the dense layer reading `y` where that is
    /// the only reader, else in its own pass (as for [`Tape::linear_act`]). `slope ≥ 0`.
    pub fn pair_embed_act(
        &mut self,
        cmds: &mut Commands,
        f: Var,
        p: &LinearParam,
        ix: &Arc<PairIndex>,
        slope: f32,
    ) -> Result<Var> {
        fused_slope("pair_embed_act", slope)?;
        let y = self.embed(cmds, f, p, ix, Some(slope))?;
        self.act[y.0] = Some(slope);
        Ok(y)
    }

    fn embed(
        &mut self,
        cmds: &mut Commands,
        f: Var,
        p: &LinearParam,
        ix: &Arc<PairIndex>,
        slope: Option<f32>,
    ) -> Result<Var> {
        let ft = self.values[f.0].clone();
        check_cameras(&ft, ix)?;
        let y = self.new_value(ix.rows, p.w.out, true)?;
        let w = EmbedWeight { w: p.w, bias_off: p.b };
        pair_embed::forward_act(
            cmds,
            ix,
            &ft.buf,
            ft.cols,
            &p.values,
            w,
            &self.values[y.0].binding(),
            slope,
        )?;
        self.uses[f.0] += 1;
        self.ops.push(Op::PairEmbed { f, y, p: p.clone(), ix: ix.clone(), slope });
        Ok(y)
    }

    /// LayerNorm over the columns of `x` (`[rows, d]`), as `torch.nn.LayerNorm(d, eps)`:
    /// `y = (x − mean)/sqrt(var + eps)·γ + β`; γ, β's gradients go to `p`'s parameter set.
    pub fn layer_norm(&mut self, cmds: &mut Commands, x: Var, p: &NormParam, eps: f32) -> Result<Var> {
        let xt = self.values[x.0].clone();
        if xt.cols != p.d {
            return Err(Error::shape("layer norm input columns", p.d, xt.cols));
        }
        let stats = Tensor::empty(&self.engine, xt.rows, 2)?;
        let y = self.new_value(xt.rows, xt.cols, true)?;
        layer_norm::forward(
            cmds,
            xt.rows,
            p,
            eps,
            &xt.binding(),
            &stats.binding(),
            &self.values[y.0].binding(),
        )?;
        self.uses[x.0] += 1;
        self.ops.push(Op::LayerNorm { x, y, p: p.clone(), eps, stats });
        Ok(y)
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
        if qt.rows != ix.rows {
            return Err(Error::shape("attention input rows (cameras)", ix.rows, qt.rows));
        }
        if !qt.cols.is_multiple_of(3) {
            return Err(Error::shape("attention input columns (q | k | v)", "a multiple of 3", qt.cols));
        }
        let d = qt.cols / 3;
        let probs = Tensor::empty(&self.engine, ix.probs_len(heads).max(1), 1)?;
        let y = self.new_value(qt.rows, d, self.needs_grad[qkv.0])?;
        attention::forward(cmds, ix, d, heads, &qt.binding(), &probs.binding(), &self.values[y.0].binding())?;
        self.uses[qkv.0] += 1;
        self.ops.push(Op::Attention { qkv, y, ix: ix.clone(), heads, probs });
        Ok(y)
    }

    /// The same values seen as `rows × cols` (no copy), e.g. `[n, 9]` as `[3n, 3]`.
    pub fn reshape(&mut self, x: Var, rows: usize, cols: usize) -> Result<Var> {
        let xt = self.values[x.0].clone();
        if rows * cols != xt.len() {
            return Err(Error::shape("reshape", xt.len(), format!("{rows}×{cols}")));
        }
        let y = self.push(Tensor { buf: xt.buf.clone(), rows, cols }, self.needs_grad[x.0]);
        self.uses[x.0] += 1;
        self.ops.push(Op::Reshape { x, y });
        Ok(y)
    }

    /// The masked, scaled L1 loss of docs/spec.md §4; returns the loss as a `1 × 1` value.
    pub fn l1_loss(&mut self, cmds: &mut Commands, pred: Var, spec: LossSpec) -> Result<Var> {
        let pt = self.values[pred.0].clone();
        if pt.cols != 3 {
            return Err(Error::shape("loss prediction columns", 3, pt.cols));
        }
        if (spec.target.rows, spec.target.cols) != (pt.rows, 3) || spec.mask.len() != pt.rows {
            return Err(Error::shape(
                "loss targets / mask rows",
                pt.rows,
                format!("{} / {}", spec.target.rows, spec.mask.len()),
            ));
        }
        let loss = self.new_value(1, 1, false)?;
        let partial = Tensor::empty(&self.engine, spec.sequences, 1)?;
        let (rows, inputs) = spec.bind(&pt);
        l1_loss::forward(cmds, &rows, &inputs, &partial.binding(), &self.values[loss.0].binding())?;
        self.uses[pred.0] += 1;
        self.ops.push(Op::L1 { pred, loss, spec });
        Ok(loss)
    }

    /// The decode layer `y = lrelu(x) Wᵀ + b` (`p` is `[3, k]`) and [`Tape::l1_loss`] of `y` in
    /// one fused op ([`decode_loss`]); returns the loss as a `1 × 1` value. Its forward pass
    /// also computes dL/dx and the weight-gradient partials, which `backward` only files.
    pub fn decode_l1_loss(
        &mut self,
        cmds: &mut Commands,
        x: Var,
        p: &LinearParam,
        slope: f32,
        spec: LossSpec,
    ) -> Result<Var> {
        let xt = self.values[x.0].clone();
        if p.w.out != 3 || xt.cols != p.w.inp {
            return Err(Error::shape(
                "decode input columns → 3 outputs",
                format!("{} → 3", p.w.inp),
                format!("{} → {}", xt.cols, p.w.out),
            ));
        }
        if (spec.target.rows, spec.target.cols) != (xt.rows, 3) || spec.mask.len() != xt.rows {
            return Err(Error::shape(
                "loss targets / mask rows",
                xt.rows,
                format!("{} / {}", spec.target.rows, spec.mask.len()),
            ));
        }
        let dx = Tensor::empty(&self.engine, xt.rows, xt.cols)?;
        let part = Tensor::empty(&self.engine, decode_loss::partials_len(xt.rows, xt.cols), 1)?;
        let rows = spec.rows(xt.rows);
        let inputs = DecodeInputs {
            h: xt.binding(),
            target: spec.target.binding(),
            mask: spec.mask.binding(),
            z_offset: spec.z_offset,
        };
        // A fused activation's output (block2.3's epilogue) is used as it is; the kernel still
        // masks dX by lrelu', so dX is the pre-activation gradient.
        let activated = match self.act[x.0] {
            Some(s) if s == slope => true,
            Some(s) => {
                return Err(Error::InvalidInput(format!(
                    "the decode loss's slope {slope} differs from its input's fused activation ({s})"
                )))
            }
            None => false,
        };
        let wt = DecodeWeight { w: p.w, bias_off: p.b, slope, input_activated: activated };
        decode_loss::forward(
            cmds,
            &rows,
            xt.cols,
            &inputs,
            &p.values,
            &wt,
            spec.weight,
            &dx.binding(),
            &part.binding(),
        )?;
        // The loss is element 0 of the partials (the value shares their buffer).
        let loss = self.push(Tensor { buf: part.buf.clone(), rows: 1, cols: 1 }, false);
        self.uses[x.0] += 1;
        self.ops.push(Op::DecodeL1 { x, loss, p: p.clone(), slope, activated, dx, part });
        Ok(loss)
    }

    // ---- backward ----------------------------------------------------------------------

    /// A gradient buffer for `v`, and whether a gradient is already there to add to.
    fn grad_slot(&mut self, v: Var) -> Result<(Tensor, bool)> {
        if let Some(g) = &self.grads[v.0] {
            return Ok((g.clone(), true));
        }
        let t = &self.values[v.0];
        let g = Tensor::empty(&self.engine, t.rows, t.cols)?;
        self.grads[v.0] = Some(g.clone());
        Ok((g, false))
    }

    /// Writes `result` (a freshly computed gradient) into `v`'s gradient, adding if needed.
    /// Used by kernels that can only overwrite.
    fn deposit(
        &mut self,
        cmds: &mut Commands,
        v: Var,
        write: impl FnOnce(&mut Commands, &Tensor) -> Result<()>,
    ) -> Result<()> {
        let (g, exists) = self.grad_slot(v)?;
        if !exists {
            return write(cmds, &g);
        }
        let tmp = Tensor::empty(&self.engine, g.rows, g.cols)?;
        write(cmds, &tmp)?;
        activation::accumulate(cmds, g.len(), &tmp.binding(), &g.binding(), true)
    }

    /// Walks the tape in reverse from every recorded loss, accumulating gradients of the
    /// values that need them and of every parameter used (into the parameter sets' gradient
    /// buffers, which the caller zeroes before the step).
    pub fn backward(&mut self, cmds: &mut Commands) -> Result<()> {
        let ops = std::mem::take(&mut self.ops);
        let result = (|| {
            for op in ops.iter().rev() {
                self.backward_op(cmds, op)?;
            }
            Ok(())
        })();
        self.ops = ops;
        result
    }

    fn backward_op(&mut self, cmds: &mut Commands, op: &Op) -> Result<()> {
        if let Op::L1 { pred, spec, .. } = op {
            let pt = self.values[pred.0].clone();
            let partial = Tensor::empty(&self.engine, spec.sequences, 1)?;
            let (rows, inputs) = spec.bind(&pt);
            let w = spec.weight;
            return self.deposit(cmds, *pred, |c, g| {
                l1_loss::backward(c, &rows, &inputs, w, &g.binding(), &partial.binding())
            });
        }
        if let Op::DecodeL1 { x, p, slope, activated, dx, part, .. } = op {
            let wt = DecodeWeight { w: p.w, bias_off: p.b, slope: *slope, input_activated: *activated };
            decode_loss::backward(cmds, dx.rows, dx.cols, &part.buf, &p.grads, &wt)?;
            if *activated && self.needs_grad[x.0] {
                // dx is w.r.t. the activation's input: only valid as that value's sole gradient.
                if self.uses[x.0] != 1 || self.grads[x.0].is_some() {
                    return Err(Error::InvalidInput(
                        "a fused activation read by the decode loss must have no other reader".into(),
                    ));
                }
                self.grads[x.0] = Some(dx.clone());
                self.pre_act[x.0] = true;
                return Ok(());
            }
            if self.needs_grad[x.0] {
                match &self.grads[x.0] {
                    None => self.grads[x.0] = Some(dx.clone()),
                    Some(g) => activation::accumulate(cmds, g.len(), &dx.binding(), &g.binding(), true)?,
                }
            }
            return Ok(());
        }
        if let Op::LinearDualAct { x, h, a, p, slope } = op {
            // a's gradient, where a reader left one in a's grad slot (not the fused dX, which
            // puts its share into h's), joins h's: as it is if already w.r.t. the activation's
            // input, else through the derivative.
            if let Some(da) = self.grads[a.0].clone() {
                let at = self.values[a.0].clone();
                let (dh, acc) = self.grad_slot(*h)?;
                if self.pre_act[a.0] {
                    activation::accumulate(cmds, da.len(), &da.binding(), &dh.binding(), acc)?;
                } else {
                    activation::leaky_relu_backward(
                        cmds,
                        at.len(),
                        *slope,
                        &at.binding(),
                        &da.binding(),
                        &dh.binding(),
                        acc,
                    )?;
                }
            }
            if let Some(dh) = self.grads[h.0].clone() {
                self.dense_backward(cmds, *x, p, &dh)?;
            }
            return Ok(());
        }
        let Some(dy) = self.grads[op.output().0].clone() else { return Ok(()) };
        match op {
            Op::Linear { x, p, .. } => self.dense_backward(cmds, *x, p, &dy)?,
            Op::LinearAct { x, y, p, slope } => {
                let dz = self.act_grad(cmds, *y, *slope, dy)?;
                self.dense_backward(cmds, *x, p, &dz)?
            }
            Op::LinearResAct { x, res, y, p, slope } => {
                let dz = self.act_grad(cmds, *y, *slope, dy)?;
                self.dense_backward(cmds, *x, p, &dz)?;
                if self.needs_grad[res.0] {
                    // The residual's share of dZ: a copy (no kernel) into a fresh gradient,
                    // an add into one that exists.
                    match self.grads[res.0].clone() {
                        Some(g) => activation::accumulate(cmds, dz.len(), &dz.binding(), &g.binding(), true)?,
                        None => {
                            let (g, _) = self.grad_slot(*res)?;
                            cmds.copy(dz.exact_binding(), g.exact_binding());
                        }
                    }
                }
            }
            Op::LeakyRelu { x, slope, .. } => {
                if self.needs_grad[x.0] {
                    let xt = self.values[x.0].clone();
                    let (dx, acc) = self.grad_slot(*x)?;
                    activation::leaky_relu_backward(
                        cmds,
                        xt.len(),
                        *slope,
                        &xt.binding(),
                        &dy.binding(),
                        &dx.binding(),
                        acc,
                    )?;
                }
            }
            Op::Add { a, b, .. } => {
                for v in [*a, *b] {
                    if self.needs_grad[v.0] {
                        let (dv, acc) = self.grad_slot(v)?;
                        activation::accumulate(cmds, dy.len(), &dy.binding(), &dv.binding(), acc)?;
                    }
                }
            }
            Op::PairGather { f, ix, .. } => {
                if self.needs_grad[f.0] {
                    let d = self.values[f.0].cols;
                    let ix = ix.clone();
                    self.deposit(cmds, *f, |c, g| {
                        pair_gather::gather_backward(c, &ix, &dy.binding(), d, &g.binding())
                    })?;
                }
            }
            Op::PairEmbed { f, y, p, ix, slope } => {
                let dy = match slope {
                    Some(s) => self.act_grad(cmds, *y, *s, dy)?,
                    None => dy,
                };
                let ft = self.values[f.0].clone();
                let df = if self.needs_grad[f.0] { Some(self.grad_slot(*f)?) } else { None };
                let w = EmbedWeight { w: p.w, bias_off: p.b };
                pair_embed::backward(
                    cmds,
                    ix,
                    &ft.buf,
                    ft.cols,
                    &dy.buf,
                    &p.values,
                    &p.grads,
                    w,
                    df.as_ref().map(|(g, acc)| (&g.buf, *acc)),
                )?;
            }
            Op::Reshape { x, .. } => {
                if self.needs_grad[x.0] {
                    let (dx, acc) = self.grad_slot(*x)?;
                    activation::accumulate(cmds, dy.len(), &dy.binding(), &dx.binding(), acc)?;
                }
            }
            Op::LayerNorm { x, p, eps, stats, .. } => {
                let xt = self.values[x.0].clone();
                let dx = if self.needs_grad[x.0] { Some(self.grad_slot(*x)?) } else { None };
                let dx_binding = dx.as_ref().map(|(g, acc)| (g.binding(), *acc));
                layer_norm::backward(
                    cmds,
                    xt.rows,
                    p,
                    *eps,
                    &xt.binding(),
                    &stats.binding(),
                    &dy.binding(),
                    dx_binding.as_ref().map(|(b, acc)| (b, *acc)),
                )?;
            }
            Op::Attention { qkv, ix, heads, probs, .. } => {
                if self.needs_grad[qkv.0] {
                    let qt = self.values[qkv.0].clone();
                    let ds = Tensor::empty(&self.engine, probs.rows, 1)?;
                    let (dq, acc) = self.grad_slot(*qkv)?;
                    attention::backward(
                        cmds,
                        ix,
                        qt.cols / 3,
                        *heads,
                        &qt.binding(),
                        &probs.binding(),
                        &dy.binding(),
                        &ds.binding(),
                        &dq.binding(),
                        acc,
                    )?;
                }
            }
            Op::L1 { .. } | Op::DecodeL1 { .. } | Op::LinearDualAct { .. } => {}
        }
        Ok(())
    }

    /// dZ = dY ⊙ lrelu'(y) for a fused activation's output `y`: already applied by the
    /// reader's dX (the gradient is then w.r.t. the activation's input), else here.
    fn act_grad(&mut self, cmds: &mut Commands, y: Var, slope: f32, dy: Tensor) -> Result<Tensor> {
        if self.pre_act[y.0] {
            return Ok(dy);
        }
        let yt = self.values[y.0].clone();
        let dz = Tensor::empty(&self.engine, yt.rows, yt.cols)?;
        activation::leaky_relu_backward(
            cmds,
            yt.len(),
            slope,
            &yt.binding(),
            &dy.binding(),
            &dz.binding(),
            false,
        )?;
        Ok(dz)
    }

    /// dW, db and (where needed) dX of a dense layer with input `x` and output gradient `dy`.
    /// Where `x` is a fused `linear_act`'s output read by this layer alone, dX carries the
    /// activation's derivative in its epilogue and is stored as that value's pre-activation
    /// gradient.
    fn dense_backward(&mut self, cmds: &mut Commands, x: Var, p: &LinearParam, dy: &Tensor) -> Result<()> {
        let xt = self.values[x.0].clone();
        linear::backward_weight(cmds, &rows_view(dy), &rows_view(&xt), xt.rows, &p.grads, p.w, Some(p.b))?;
        if !self.needs_grad[x.0] {
            return Ok(());
        }
        match self.act[x.0] {
            Some(slope) if self.uses[x.0] == 1 && self.grads[x.0].is_none() => {
                // dZ = (dY W) ⊙ lrelu'(x): x's pre-activation gradient. Where x = lrelu(h) with
                // h on the tape (linear_dual_act), it is h's, plus what h already has, into a
                // fresh buffer that becomes h's gradient (C holds partial sums meanwhile).
                let (dz, res) = match self.act_input[x.0] {
                    Some(h) => (Tensor::empty(&self.engine, xt.rows, xt.cols)?, self.grads[h.0].clone()),
                    None => (self.grad_slot(x)?.0, None),
                };
                let (xv, dzv, rv) = (rows_view(&xt), rows_view(&dz), res.as_ref().map(rows_view));
                let dyv = rows_view(dy);
                linear::backward_input_act(
                    cmds,
                    &dyv,
                    xt.rows,
                    &p.values,
                    p.w,
                    &xv,
                    slope,
                    rv.as_ref(),
                    &dzv,
                )?;
                if let Some(h) = self.act_input[x.0] {
                    self.grads[h.0] = Some(dz);
                }
                self.pre_act[x.0] = true;
            }
            _ => {
                let (dx, acc) = self.grad_slot(x)?;
                linear::backward_input(cmds, &rows_view(dy), xt.rows, &p.values, p.w, &rows_view(&dx), acc)?;
            }
        }
        Ok(())
    }

    /// Reads every recorded value and gradient back (after submission) and names the first
    /// op whose output is not finite: the forward outputs in order, then the gradients in
    /// the order backward produced them. For anomaly detection; it stalls the queue.
    pub fn find_non_finite(&self) -> Result<Option<Error>> {
        for op in &self.ops {
            let y = op.output();
            if has_non_finite(&self.values[y.0].to_host(&self.engine)?) {
                return Ok(Some(Error::Anomaly {
                    op: op.name().into(),
                    tensor: format!("value #{}", y.0),
                    phase: Phase::Forward,
                }));
            }
        }
        for op in self.ops.iter().rev() {
            let inputs: Vec<Var> = match op {
                Op::Linear { x, .. }
                | Op::LinearAct { x, .. }
                | Op::LeakyRelu { x, .. }
                | Op::Reshape { x, .. }
                | Op::LayerNorm { x, .. }
                | Op::DecodeL1 { x, .. } => vec![*x],
                Op::Attention { qkv, .. } => vec![*qkv],
                Op::Add { a, b, .. } => vec![*a, *b],
                Op::LinearResAct { x, res, .. } => vec![*x, *res],
                Op::LinearDualAct { x, .. } => vec![*x],
                Op::PairGather { f, .. } | Op::PairEmbed { f, .. } => vec![*f],
                Op::L1 { pred, .. } => vec![*pred],
            };
            for v in inputs {
                if let Some(g) = &self.grads[v.0] {
                    if has_non_finite(&g.to_host(&self.engine)?) {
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

fn has_non_finite(v: &[f32]) -> bool {
    v.iter().any(|x| !x.is_finite())
}

fn check_cameras(f: &Tensor, ix: &PairIndex) -> Result<()> {
    if f.rows != ix.cameras {
        return Err(Error::shape("feature rows (cameras)", ix.cameras, f.rows));
    }
    Ok(())
}
