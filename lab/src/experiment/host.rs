//! The transformer host: RelPose++ in miniature on the engine.
//!
//! ```text
//! x_k   = [obs_k ; onehot(k)]                        # observation + view index (camera 0 is the reference)
//! h     = T2(lrelu(T1(x_k)))                         # token MLP, D_in + 8 → d → d   ("pre" features)
//! L ×:  h = h + Wo · MHSA(Wqkv · LN(h))              # self-attention within the sequence
//!       h = h + M2(lrelu(M1(LN(h))))                 # MLP, d → 2d → d
//! f     = LN(h)                                      # the features f ("post")
//! R̂_ij  = Rot([f_i ; f_j])       every pair i < j    # 2d → H → H → 9
//! t̂_j   = Tr([f_0 ; f_j])        j ≥ 1               # 2d → H → H → 3
//! t̂_0   = Tr0(f_0)                                    # d → H → H → 3
//! ```
//!
//! Rotation is supervised on every pair of the sequence (L1 on the 9 numbers of
//! `R_ij = R_j R_iᵀ`; evaluation projects `R̂_0k` to SO(3), camera 0 at the identity),
//! translation per view in RelPose++'s normalised frame (`super::frame`). RelPose++ reads
//! `[f_j ; f_0]` for every j; the engine's anchor rows are `[f_0 ; f_j]` for j ≥ 1 (the same
//! layer with its weight halves swapped), and the row j = 0, `[f_0 ; f_0]`, is a function of
//! f_0 alone: a head of the same shape on f_0 (a per-view layer whose loss is masked to
//! camera 0). `L_trans` is the mean L1 over the 3 numbers of all n views, `L_rot` over the
//! 9 numbers of all pairs.
use super::data::Batch;
use super::frame::HostTargets;
use super::model::{project_to_so3, OriLoss};
use super::scene::MAX_VIEWS;
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;
use tgraph::geometry::pose::Pose;
use tgraph::gpu::{Commands, Engine};
use tgraph::ops::adamw::AdamWConfig;
use tgraph::ops::attention::SeqIndex;
use tgraph::ops::pair_gather::{PairIndex, PairMode};
use tgraph::LayoutCache;
use tgraph::{linear_tensors, norm_tensors, ParamSet};
use tgraph::{BatchLayout, Error, Result, Tensor};
use tgraph::{LossRows, LossSpec, Tape, Var};

/// Sizes of the transformer host.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TransformerConfig {
    /// Observation width D_in (the view-index one-hot of [`MAX_VIEWS`] is appended).
    pub input_dim: usize,
    /// Width d of tokens and features.
    pub width: usize,
    /// Attention heads (d must be a multiple).
    pub heads: usize,
    /// Transformer layers L.
    pub layers: usize,
    /// Hidden width of the pose heads H.
    pub head_hidden: usize,
    /// LeakyReLU slope.
    pub negative_slope: f64,
    /// LayerNorm ε (PyTorch's default).
    pub eps: f64,
}

impl TransformerConfig {
    /// The experiment's default sizes for `input_dim` inputs (see `docs/experiment.md`).
    pub fn new(input_dim: usize) -> Self {
        TransformerConfig {
            input_dim,
            width: 64,
            heads: 4,
            layers: 1,
            head_hidden: 64,
            negative_slope: 0.01,
            eps: 1e-5,
        }
    }

    /// Checks widths.
    pub fn validate(&self) -> Result<()> {
        if [self.input_dim, self.width, self.heads, self.layers, self.head_hidden].contains(&0) {
            return Err(Error::InvalidInput(format!("transformer sizes must be positive: {self:?}")));
        }
        if !self.width.is_multiple_of(self.heads) {
            return Err(Error::InvalidInput(format!(
                "width {} is not a multiple of {} heads",
                self.width, self.heads
            )));
        }
        Ok(())
    }

    fn token_width(&self) -> usize {
        self.input_dim + MAX_VIEWS
    }

    fn linears(&self) -> Vec<(String, usize, usize)> {
        let (d, h) = (self.width, self.head_hidden);
        let mut v = vec![("tok.0".to_string(), self.token_width(), d), ("tok.2".into(), d, d)];
        for l in 0..self.layers {
            v.push((format!("layers.{l}.qkv"), d, 3 * d));
            v.push((format!("layers.{l}.out"), d, d));
            v.push((format!("layers.{l}.mlp.0"), d, 2 * d));
            v.push((format!("layers.{l}.mlp.2"), 2 * d, d));
        }
        for (name, inp) in [("rot", 2 * d), ("trans", 2 * d), ("trans0", d)] {
            v.push((format!("{name}.0"), inp, h));
            v.push((format!("{name}.2"), h, h));
            v.push((format!("{name}.out"), h, if name == "rot" { 9 } else { 3 }));
        }
        v
    }

    fn norms(&self) -> Vec<String> {
        let mut v: Vec<String> = vec!["tok.norm".into()];
        v.extend((0..self.layers).flat_map(|l| [format!("layers.{l}.norm1"), format!("layers.{l}.norm2")]));
        v.push("norm".into());
        v
    }

    /// Parameters (LayerNorms included).
    pub fn num_params(&self) -> usize {
        self.linears().iter().map(|(_, i, o)| i * o + o).sum::<usize>() + 2 * self.width * self.norms().len()
    }
}

/// Per-layout GPU state: the attention index, the pair and anchor indices, loss offsets,
/// scales and masks.
struct Entry {
    seq: Arc<SeqIndex>,
    pairs: Arc<PairIndex>,
    anchor: Arc<PairIndex>,
    /// `3 · row_off[0..=B]` of the pair index (3 loss rows per rotation).
    /// Three loss rows (a rotation's rows) per pair row.
    rot_rows: LossRows,
    rot_scale: Tensor,
    trans_scale: Tensor,
    ones_rot: Tensor,
    ones_anchor: Tensor,
    /// 1 at camera 0 of every sequence.
    first: Tensor,
}

/// Outputs of one forward pass.
#[derive(Clone, Copy, Debug)]
pub struct TransformerForward {
    /// Tokens before the transformer `[N, d]` (`--tgraph-features pre`).
    pub tokens: Var,
    /// Features f after the final LayerNorm `[N, d]` (`post`, the default).
    pub features: Var,
    /// `[pairs, 9]`.
    pub rotation: Var,
    /// `[N − B, 3]`, anchor rows (j ≥ 1).
    pub translation: Var,
    /// `[N, 3]`, read at camera 0 only.
    pub translation0: Var,
}

/// The transformer host with its AdamW state.
pub struct TransformerHost {
    engine: Engine,
    cfg: TransformerConfig,
    params: ParamSet,
    adamw: AdamWConfig,
    layouts: LayoutCache<Entry>,
}

impl std::fmt::Debug for TransformerHost {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TransformerHost").field("config", &self.cfg).finish()
    }
}

impl TransformerHost {
    /// Fresh weights: PyTorch's `nn.Linear` init (U(±1/√fan_in), seeded), LayerNorm γ = 1, β = 0.
    pub fn new(
        engine: &Engine,
        cfg: TransformerConfig,
        adamw: AdamWConfig,
        seed: u64,
    ) -> Result<TransformerHost> {
        cfg.validate()?;
        let lin = cfg.linears();
        let lin_ref: Vec<(&str, usize, usize)> = lin.iter().map(|(n, i, o)| (n.as_str(), *i, *o)).collect();
        let norms = cfg.norms();
        let norm_ref: Vec<(&str, usize)> = norms.iter().map(|n| (n.as_str(), cfg.width)).collect();
        let mut tensors = linear_tensors(&lin_ref);
        tensors.extend(norm_tensors(&norm_ref));
        let mut params = ParamSet::zeros(engine, &tensors)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        // One draw per linear tensor in order, as `init_linear_uniform` would; norms fixed.
        let mut host: std::collections::HashMap<String, Vec<f32>> = std::collections::HashMap::new();
        for (name, inp, out) in &lin {
            let bound = 1.0 / (*inp as f64).sqrt();
            for (suffix, len) in [("weight", inp * out), ("bias", *out)] {
                let v = (0..len).map(|_| rng.random_range(-bound..bound) as f32).collect();
                host.insert(format!("{name}.{suffix}"), v);
            }
        }
        for n in &norms {
            host.insert(format!("{n}.weight"), vec![1.0; cfg.width]);
            host.insert(format!("{n}.bias"), vec![0.0; cfg.width]);
        }
        params.load(
            &|s| {
                host.get(&s.name)
                    .cloned()
                    .ok_or_else(|| Error::Checkpoint(format!("no initial value for {}", s.name)))
            },
            None,
        )?;
        Ok(TransformerHost { engine: engine.clone(), cfg, params, adamw, layouts: LayoutCache::default() })
    }

    /// The sizes.
    pub fn config(&self) -> &TransformerConfig {
        &self.cfg
    }

    /// Changes the AdamW hyper-parameters (e.g. a learning-rate drop).
    pub fn set_adamw(&mut self, cfg: AdamWConfig) {
        self.adamw = cfg;
    }

    /// All parameters, flat (for bitwise comparisons).
    pub fn flat_values(&self) -> Result<Vec<f32>> {
        self.params.flat_values()
    }

    /// The named parameter tensors (to tell the token MLP from the attention in tests).
    pub fn params(&self) -> &ParamSet {
        &self.params
    }

    fn entry(&mut self, layout: &BatchLayout) -> Result<Arc<Entry>> {
        let engine = self.engine.clone();
        self.layouts.get_or_build(layout, |layout| {
            let pairs = Arc::new(PairIndex::new(&engine, layout, PairMode::RelativeT)?);
            let anchor = Arc::new(PairIndex::new(&engine, layout, PairMode::Anchor)?);
            let b = layout.num_sequences();
            let n = layout.num_cameras();
            let mut first = vec![0.0f32; n];
            for s in 0..b {
                first[layout.cameras(s).start] = 1.0;
            }
            // Mean reduction over every element of a loss in the batch.
            Ok(Entry {
                seq: Arc::new(SeqIndex::new(&engine, layout)?),
                rot_rows: LossRows::new(&engine, layout, PairMode::RelativeT, 3)?,
                rot_scale: Tensor::from_host_kept(&engine, &vec![1.0 / (9.0 * pairs.rows as f32); b], b, 1)?,
                trans_scale: Tensor::from_host_kept(&engine, &vec![1.0 / (3.0 * n as f32); b], b, 1)?,
                ones_rot: Tensor::from_host_kept(&engine, &vec![1.0; 3 * pairs.rows], 3 * pairs.rows, 1)?,
                ones_anchor: Tensor::from_host_kept(&engine, &vec![1.0; anchor.rows], anchor.rows, 1)?,
                first: Tensor::from_host_kept(&engine, &first, n, 1)?,
                pairs,
                anchor,
            })
        })
    }

    /// The token input of a batch: every observation row with the one-hot of its view index.
    pub fn inputs(&self, batch: &Batch) -> Result<Vec<f32>> {
        let d = self.cfg.input_dim;
        let n = batch.layout.num_cameras();
        if batch.observations.len() != n * d {
            return Err(Error::shape("observations", n * d, batch.observations.len()));
        }
        let w = self.cfg.token_width();
        let mut x = vec![0.0f32; n * w];
        for s in 0..batch.layout.num_sequences() {
            for (k, row) in batch.layout.cameras(s).enumerate() {
                x[row * w..row * w + d].copy_from_slice(&batch.observations[row * d..(row + 1) * d]);
                x[row * w + d + k] = 1.0;
            }
        }
        Ok(x)
    }

    /// Records the forward pass of a batch on `tape`.
    pub fn record_forward(
        &mut self,
        tape: &mut Tape,
        cmds: &mut Commands,
        batch: &Batch,
    ) -> Result<TransformerForward> {
        let layout = &batch.layout;
        let e = self.entry(layout)?;
        let x = self.inputs(batch)?;
        let x = tape
            .input(Tensor::from_host(&self.engine, &x, layout.num_cameras(), self.cfg.token_width())?, false);
        let (p, slope, eps) = (&self.params, self.cfg.negative_slope as f32, self.cfg.eps as f32);
        let mlp = |tape: &mut Tape, cmds: &mut Commands, x: Var, a: &str, b: &str| -> Result<Var> {
            let h = tape.linear(cmds, x, &p.linear(a)?)?;
            let h = tape.leaky_relu(cmds, h, slope)?;
            tape.linear(cmds, h, &p.linear(b)?)
        };
        // The embedding's LayerNorm (as BERT's): at PyTorch's init the token MLP's output is
        // an order of magnitude smaller than what each residual branch adds, and a branch's
        // first contribution is nearly the same for every view of a sequence (attention is
        // uniform at init). Without it the per-view signal is swamped and training sits on a
        // plateau (predicting the mean pose) for hundreds of steps, ending at a seed-dependent
        // step; with it the views stay distinguishable from the first step.
        let tokens = mlp(tape, cmds, x, "tok.0", "tok.2")?;
        let tokens = tape.layer_norm(cmds, tokens, &p.norm("tok.norm")?, eps)?;
        let mut h = tokens;
        for l in 0..self.cfg.layers {
            let a = tape.layer_norm(cmds, h, &p.norm(&format!("layers.{l}.norm1"))?, eps)?;
            let qkv = tape.linear(cmds, a, &p.linear(&format!("layers.{l}.qkv"))?)?;
            let a = tape.attention(cmds, qkv, &e.seq, self.cfg.heads)?;
            let a = tape.linear(cmds, a, &p.linear(&format!("layers.{l}.out"))?)?;
            h = tape.add(cmds, h, a)?;
            let m = tape.layer_norm(cmds, h, &p.norm(&format!("layers.{l}.norm2"))?, eps)?;
            let m = mlp(tape, cmds, m, &format!("layers.{l}.mlp.0"), &format!("layers.{l}.mlp.2"))?;
            h = tape.add(cmds, h, m)?;
        }
        let features = tape.layer_norm(cmds, h, &p.norm("norm")?, eps)?;
        let head = |tape: &mut Tape, cmds: &mut Commands, first: Var, name: &str| -> Result<Var> {
            let h = tape.leaky_relu(cmds, first, slope)?;
            let h = tape.linear(cmds, h, &p.linear(&format!("{name}.2"))?)?;
            let h = tape.leaky_relu(cmds, h, slope)?;
            tape.linear(cmds, h, &p.linear(&format!("{name}.out"))?)
        };
        let r0 = tape.pair_embed(cmds, features, &p.linear("rot.0")?, &e.pairs)?;
        let rotation = head(tape, cmds, r0, "rot")?;
        let t0 = tape.pair_embed(cmds, features, &p.linear("trans.0")?, &e.anchor)?;
        let translation = head(tape, cmds, t0, "trans")?;
        let z0 = tape.linear(cmds, features, &p.linear("trans0.0")?)?;
        let translation0 = head(tape, cmds, z0, "trans0")?;
        Ok(TransformerForward { tokens, features, rotation, translation, translation0 })
    }

    /// Zeroes the gradients, records forward and `L_ori` = `L_rot` + `L_trans`.
    pub fn record_loss(
        &mut self,
        tape: &mut Tape,
        cmds: &mut Commands,
        batch: &Batch,
    ) -> Result<(TransformerForward, OriLoss)> {
        let layout = &batch.layout;
        let targets = HostTargets::new(&batch.poses, layout)?;
        let e = self.entry(layout)?;
        let (b, n) = (layout.num_sequences(), layout.num_cameras());
        let (rows, arows) = (e.pairs.rows, e.anchor.rows);
        self.params.zero_grads(cmds);
        let fwd = self.record_forward(tape, cmds, batch)?;
        let spec = |rows: &LossRows, target: Tensor, mask: &Tensor, scale: &Tensor| {
            LossSpec::new(rows, target, mask.clone(), scale.clone())
        };
        let rot3 = tape.reshape(fwd.rotation, 3 * rows, 3)?;
        let rot_t = Tensor::from_host(&self.engine, &targets.rotation, 3 * rows, 3)?;
        let rotation = tape.l1_loss(cmds, rot3, spec(&e.rot_rows, rot_t, &e.ones_rot, &e.rot_scale)?)?;
        // Anchor rows are cameras 1..n of each sequence, in order: the targets without camera 0.
        let mut anchor_t = Vec::with_capacity(3 * arows);
        for s in 0..b {
            let c = layout.cameras(s);
            anchor_t.extend_from_slice(&targets.translation[3 * (c.start + 1)..3 * c.end]);
        }
        let at = Tensor::from_host(&self.engine, &anchor_t, arows, 3)?;
        let la = tape.l1_loss(
            cmds,
            fwd.translation,
            spec(&LossRows::of_pairs(&e.anchor), at, &e.ones_anchor, &e.trans_scale)?,
        )?;
        let t0 = Tensor::from_host(&self.engine, &targets.translation, n, 3)?;
        let l0 = tape.l1_loss(
            cmds,
            fwd.translation0,
            spec(&LossRows::per_camera(&e.anchor), t0, &e.first, &e.trans_scale)?,
        )?;
        Ok((fwd, OriLoss { rotation, translation: la, translation0: Some(l0) }))
    }

    /// Records the AdamW step (after `tape.backward`).
    pub fn update(&mut self, cmds: &mut Commands) -> Result<()> {
        let cfg = self.adamw;
        self.params.adamw_step(cmds, &cfg)
    }

    /// Predicted poses of a batch in each sequence's normalised frame: camera 0 at the
    /// identity rotation, camera k at the projected `R̂_0k`, translations as regressed.
    pub fn predict(&mut self, batch: &Batch) -> Result<Vec<Pose>> {
        let layout = &batch.layout;
        let mut cmds = self.engine.commands("transformer predict");
        let mut tape = Tape::new(&self.engine);
        let fwd = self.record_forward(&mut tape, &mut cmds, batch)?;
        let rid = tape.value(fwd.rotation).readback(&mut cmds)?;
        let tid = tape.value(fwd.translation).readback(&mut cmds)?;
        let t0id = tape.value(fwd.translation0).readback(&mut cmds)?;
        let done = cmds.submit()?;
        let (rot, trans, trans0) = (done.read_f32(rid)?, done.read_f32(tid)?, done.read_f32(t0id)?);
        let v3 = |v: &[f32], i: usize| DVec3::new(v[3 * i] as f64, v[3 * i + 1] as f64, v[3 * i + 2] as f64);
        let mut poses = Vec::with_capacity(layout.num_cameras());
        let (mut pair_base, mut anchor_row) = (0usize, 0usize);
        for s in 0..layout.num_sequences() {
            let c = layout.cameras(s);
            poses.push(Pose::new(glam::DMat3::IDENTITY, v3(&trans0, c.start)));
            for k in 1..c.len() {
                // Pair (0, k) is the first pair of column k in the official order.
                let r = &rot[9 * (pair_base + tgraph::num_pairs(k))..][..9];
                let rm = project_to_so3([
                    [r[0] as f64, r[1] as f64, r[2] as f64],
                    [r[3] as f64, r[4] as f64, r[5] as f64],
                    [r[6] as f64, r[7] as f64, r[8] as f64],
                ]);
                poses.push(Pose::new(rm, v3(&trans, anchor_row)));
                anchor_row += 1;
            }
            pair_base += tgraph::num_pairs(c.len());
        }
        Ok(poses)
    }
}
