//! The per-camera baseline (`--host mlp`, the ablation whose features never see the other
//! views), in the spirit of Forge-2D: a shared per-camera encoder MLP
//! turns camera k's observation into a feature f_k, and a pose head on `[f_0 ; f_k]`
//! regresses camera k's pose relative to camera 0: its rotation `R_0k = R_k R_0ᵀ` as 9
//! numbers (projected to SO(3) for evaluation) and its translation `t_0k = t_k − R_0k t_0`
//! divided by camera 0's distance to the scene centre. `L_ori` is the mean L1 of both.
//!
//! ```text
//! f_k = E2(lrelu(E1(x_k)))                       # encoder, D_in → H_e → D
//! h   = lrelu(P2(lrelu(P1([f_0 ; f_k]))))        # pose head, 2D → H_p → H_p
//! R̂   = Prot(h) (9),   t̂ = Ptrans(h) (3)
//! ```
//!
//! The T-Graph head (`tgraph::head`) trains on the same `f`, so its gradient reaches the
//! encoder; it is a training-time branch only: predictions come from the pose head.
use glam::DVec3;
use nalgebra::Matrix3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;
use tgraph::geometry::pose::{mat3_from_rows, Pose};
use tgraph::gpu::{Commands, Engine};
use tgraph::ops::adamw::AdamWConfig;
use tgraph::ops::pair_gather::{PairIndex, PairMode};
use tgraph::BatchLayout;
use tgraph::LayoutCache;
use tgraph::{linear_tensors, ParamSet};
use tgraph::{Error, Result, Tensor};
use tgraph::{LossRows, LossSpec, Tape, Var};

/// Sizes of the baseline.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ModelConfig {
    /// Observation width D_in (3 per landmark).
    pub input_dim: usize,
    /// Encoder hidden width H_e.
    pub encoder_hidden: usize,
    /// Feature width D (also the T-Graph head's input per camera).
    pub feature_dim: usize,
    /// Pose-head hidden width H_p.
    pub pose_hidden: usize,
    /// LeakyReLU slope (the T-Graph head's 0.01).
    pub negative_slope: f64,
}

impl ModelConfig {
    /// The experiment's default sizes for `input_dim` inputs: D_in → 256 → 128 and a
    /// 256 → 128 → 128 pose head (sized for lavapipe's few GFLOP/s; see the README).
    pub fn new(input_dim: usize) -> Self {
        ModelConfig {
            input_dim,
            encoder_hidden: 256,
            feature_dim: 128,
            pose_hidden: 128,
            negative_slope: 0.01,
        }
    }

    /// Checks that every width is positive.
    pub fn validate(&self) -> Result<()> {
        if [self.input_dim, self.encoder_hidden, self.feature_dim, self.pose_hidden].contains(&0) {
            return Err(Error::InvalidInput(format!("model widths must be positive: {self:?}")));
        }
        Ok(())
    }

    fn encoder_layers(&self) -> [(&'static str, usize, usize); 2] {
        [
            ("encoder.0", self.input_dim, self.encoder_hidden),
            ("encoder.2", self.encoder_hidden, self.feature_dim),
        ]
    }

    fn pose_layers(&self) -> [(&'static str, usize, usize); 4] {
        let (d, h) = (self.feature_dim, self.pose_hidden);
        [("pose.0", 2 * d, h), ("pose.2", h, h), ("pose.rot", h, 9), ("pose.trans", h, 3)]
    }

    /// Parameters of encoder and pose head.
    pub fn num_params(&self) -> usize {
        self.encoder_layers().iter().chain(&self.pose_layers()).map(|(_, i, o)| i * o + o).sum()
    }
}

/// What the baseline regresses for a batch: per anchor row (sequence s, camera k ≥ 1),
/// `R_0k` row-major and the normalised `t_0k`.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseTargets {
    /// `[rows, 9]`.
    pub rotation: Vec<f32>,
    /// `[rows, 3]`.
    pub translation: Vec<f32>,
}

impl PoseTargets {
    /// Targets of a batch of ground-truth poses; `scales[s]` divides sequence s's
    /// translations (camera 0's distance to the scene centre).
    pub fn new(poses: &[Pose], layout: &BatchLayout, scales: &[f64]) -> Result<PoseTargets> {
        if poses.len() != layout.num_cameras() || scales.len() != layout.num_sequences() {
            return Err(Error::shape(
                "poses / scales",
                format!("{} / {}", layout.num_cameras(), layout.num_sequences()),
                format!("{} / {}", poses.len(), scales.len()),
            ));
        }
        let rows = layout.num_cameras() - layout.num_sequences();
        let mut rotation = Vec::with_capacity(9 * rows);
        let mut translation = Vec::with_capacity(3 * rows);
        for (s, &scale) in scales.iter().enumerate() {
            if !(scale.is_finite() && scale > 1e-12) {
                return Err(Error::Geometry(format!(
                    "sequence {s}: translation scale {scale} is not positive"
                )));
            }
            let cams = &poses[layout.cameras(s)];
            for pk in &cams[1..] {
                let rel = cams[0].relative_to(pk);
                for r in 0..3 {
                    rotation.extend(rel.r.row(r).to_array().map(|v| v as f32));
                }
                translation.extend((rel.t / scale).to_array().map(|v| v as f32));
            }
        }
        Ok(PoseTargets { rotation, translation })
    }
}

/// The GPU index of one batch layout: anchor rows (0, k), and the row offsets and scales
/// of the two losses.
struct LayoutEntry {
    ix: Arc<PairIndex>,
    /// Three loss rows (a rotation's rows) per anchor row.
    rot_rows: LossRows,
    rot_scale: Tensor,
    trans_scale: Tensor,
    ones_rot: Tensor,
    ones_trans: Tensor,
}

/// Outputs of one forward pass.
#[derive(Clone, Copy, Debug)]
pub struct Forward {
    /// Camera features f `[N, D]`.
    pub features: Var,
    /// `[rows, 9]`.
    pub rotation: Var,
    /// `[rows, 3]`.
    pub translation: Var,
}

/// The two parts of `L_ori` (each a `1 × 1` value on the tape).
#[derive(Clone, Copy, Debug)]
pub struct OriLoss {
    /// `L_rot`: mean L1 over the 9 rotation numbers.
    pub rotation: Var,
    /// `L_trans`: mean L1 over the 3 normalised translation numbers (for the transformer
    /// host: the views j ≥ 1).
    pub translation: Var,
    /// The transformer host's camera-0 part of `L_trans` (None for the mlp host).
    pub translation0: Option<Var>,
}

/// Encoder and pose head with their AdamW state.
pub struct Baseline {
    engine: Engine,
    cfg: ModelConfig,
    encoder: ParamSet,
    pose: ParamSet,
    adamw: AdamWConfig,
    layouts: LayoutCache<LayoutEntry>,
}

impl std::fmt::Debug for Baseline {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Baseline").field("config", &self.cfg).finish()
    }
}

impl Baseline {
    /// A freshly initialised baseline (PyTorch `nn.Linear` init, seeded).
    pub fn new(engine: &Engine, cfg: ModelConfig, adamw: AdamWConfig, seed: u64) -> Result<Baseline> {
        cfg.validate()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut encoder = ParamSet::zeros(engine, &linear_tensors(&cfg.encoder_layers()))?;
        encoder.init_linear_uniform(&mut rng)?;
        let mut pose = ParamSet::zeros(engine, &linear_tensors(&cfg.pose_layers()))?;
        pose.init_linear_uniform(&mut rng)?;
        Ok(Baseline { engine: engine.clone(), cfg, encoder, pose, adamw, layouts: LayoutCache::default() })
    }

    /// The sizes.
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The engine it runs on.
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// Changes the AdamW hyper-parameters (e.g. a learning-rate drop).
    pub fn set_adamw(&mut self, cfg: AdamWConfig) {
        self.adamw = cfg;
    }

    /// Encoder and pose-head parameters, flat (for bitwise comparisons).
    pub fn flat_values(&self) -> Result<Vec<f32>> {
        let mut v = self.encoder.flat_values()?;
        v.extend(self.pose.flat_values()?);
        Ok(v)
    }

    fn layout_entry(&mut self, layout: &BatchLayout) -> Result<Arc<LayoutEntry>> {
        let engine = self.engine.clone();
        self.layouts.get_or_build(layout, |layout| {
            let ix = Arc::new(PairIndex::new(&engine, layout, PairMode::Anchor)?);
            let b = layout.num_sequences();
            // Mean reduction: every element of a loss weighs 1 / (elements of the batch), so
            // L_rot is the mean |·| over the 9 rotation numbers and L_trans over the 3
            // translation numbers (sequences of one batch share n, so this is also per sequence).
            let rows = ix.rows as f32;
            let rot_scale = vec![1.0 / (9.0 * rows); b];
            let trans_scale = vec![1.0 / (3.0 * rows); b];
            Ok(LayoutEntry {
                rot_rows: LossRows::new(&engine, layout, PairMode::Anchor, 3)?,
                rot_scale: Tensor::from_host_kept(&engine, &rot_scale, b, 1)?,
                trans_scale: Tensor::from_host_kept(&engine, &trans_scale, b, 1)?,
                ones_rot: Tensor::from_host_kept(&engine, &vec![1.0; 3 * ix.rows], 3 * ix.rows, 1)?,
                ones_trans: Tensor::from_host_kept(&engine, &vec![1.0; ix.rows], ix.rows, 1)?,
                ix,
            })
        })
    }

    /// Records the forward pass on `tape` for observations `x` (`[N, D_in]`).
    pub fn record_forward(
        &mut self,
        tape: &mut Tape,
        cmds: &mut Commands,
        x: Var,
        layout: &BatchLayout,
    ) -> Result<Forward> {
        let entry = self.layout_entry(layout)?;
        let xt = tape.value(x);
        if xt.rows() != layout.num_cameras() || xt.cols() != self.cfg.input_dim {
            return Err(Error::shape(
                "observations",
                format!("[{}, {}]", layout.num_cameras(), self.cfg.input_dim),
                format!("[{}, {}]", xt.rows(), xt.cols()),
            ));
        }
        let slope = self.cfg.negative_slope as f32;
        let (e, p) = (&self.encoder, &self.pose);
        let h = tape.linear(cmds, x, &e.linear("encoder.0")?)?;
        let h = tape.leaky_relu(cmds, h, slope)?;
        let features = tape.linear(cmds, h, &e.linear("encoder.2")?)?;
        let g = tape.pair_gather(cmds, features, &entry.ix)?;
        let h = tape.linear(cmds, g, &p.linear("pose.0")?)?;
        let h = tape.leaky_relu(cmds, h, slope)?;
        let h = tape.linear(cmds, h, &p.linear("pose.2")?)?;
        let h = tape.leaky_relu(cmds, h, slope)?;
        let rotation = tape.linear(cmds, h, &p.linear("pose.rot")?)?;
        let translation = tape.linear(cmds, h, &p.linear("pose.trans")?)?;
        Ok(Forward { features, rotation, translation })
    }

    /// Zeroes the gradients, records forward and `L_ori` (rotation and translation parts).
    pub fn record_loss(
        &mut self,
        tape: &mut Tape,
        cmds: &mut Commands,
        x: Var,
        layout: &BatchLayout,
        targets: &PoseTargets,
    ) -> Result<(Forward, OriLoss)> {
        let entry = self.layout_entry(layout)?;
        let rows = entry.ix.rows;
        if targets.rotation.len() != 9 * rows || targets.translation.len() != 3 * rows {
            return Err(Error::shape(
                "pose targets",
                format!("[{rows}, 9] / [{rows}, 3]"),
                format!("{} / {} values", targets.rotation.len(), targets.translation.len()),
            ));
        }
        self.encoder.zero_grads(cmds);
        self.pose.zero_grads(cmds);
        let fwd = self.record_forward(tape, cmds, x, layout)?;
        let rot3 = tape.reshape(fwd.rotation, 3 * rows, 3)?;
        let rot_spec = LossSpec::new(
            &entry.rot_rows,
            Tensor::from_host(&self.engine, &targets.rotation, 3 * rows, 3)?,
            entry.ones_rot.clone(),
            entry.rot_scale.clone(),
        )?;
        let trans_spec = LossSpec::new(
            &LossRows::of_pairs(&entry.ix),
            Tensor::from_host(&self.engine, &targets.translation, rows, 3)?,
            entry.ones_trans.clone(),
            entry.trans_scale.clone(),
        )?;
        let rotation = tape.l1_loss(cmds, rot3, rot_spec)?;
        let translation = tape.l1_loss(cmds, fwd.translation, trans_spec)?;
        Ok((fwd, OriLoss { rotation, translation, translation0: None }))
    }

    /// Records the AdamW steps of encoder and pose head (after `tape.backward`).
    pub fn update(&mut self, cmds: &mut Commands) -> Result<()> {
        let cfg = self.adamw;
        self.encoder.adamw_step(cmds, &cfg)?;
        self.pose.adamw_step(cmds, &cfg)
    }

    /// Predicted poses of a batch: camera 0 of every sequence at the identity, camera k at
    /// the projected `R̂_0k` and `t̂_0k` (in units of camera 0's distance to the centre).
    pub fn predict(&mut self, layout: &BatchLayout, observations: &[f32]) -> Result<Vec<Pose>> {
        let n = layout.num_cameras();
        if observations.len() != n * self.cfg.input_dim {
            return Err(Error::shape("observations", n * self.cfg.input_dim, observations.len()));
        }
        let mut cmds = self.engine.commands("baseline predict");
        let mut tape = Tape::new(&self.engine);
        let x = tape.input(Tensor::from_host(&self.engine, observations, n, self.cfg.input_dim)?, false);
        let fwd = self.record_forward(&mut tape, &mut cmds, x, layout)?;
        let rid = tape.value(fwd.rotation).readback(&mut cmds)?;
        let tid = tape.value(fwd.translation).readback(&mut cmds)?;
        let done = cmds.submit()?;
        let (rot, trans) = (done.read_f32(rid)?, done.read_f32(tid)?);
        let mut poses = Vec::with_capacity(n);
        let mut row = 0;
        for s in 0..layout.num_sequences() {
            poses.push(Pose::IDENTITY);
            for _ in 1..layout.n(s) {
                let r = &rot[9 * row..9 * row + 9];
                let t = &trans[3 * row..3 * row + 3];
                let rm = project_to_so3([
                    [r[0] as f64, r[1] as f64, r[2] as f64],
                    [r[3] as f64, r[4] as f64, r[5] as f64],
                    [r[6] as f64, r[7] as f64, r[8] as f64],
                ]);
                poses.push(Pose::new(rm, DVec3::new(t[0] as f64, t[1] as f64, t[2] as f64)));
                row += 1;
            }
        }
        Ok(poses)
    }
}

/// The rotation nearest (Frobenius) to a 3 × 3 matrix given by rows: `U diag(1, 1, ±1) Vᵀ`
/// from its SVD, the sign making the determinant +1. A non-finite or all-zero input gives
/// the identity (an untrained network may output anything; evaluation must not fail).
pub fn project_to_so3(rows: [[f64; 3]; 3]) -> glam::DMat3 {
    let m = Matrix3::from_fn(|r, c| rows[r][c]);
    if !m.iter().all(|v| v.is_finite()) || m.norm() < 1e-12 {
        return glam::DMat3::IDENTITY;
    }
    let svd = m.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else { return glam::DMat3::IDENTITY };
    let d = (u * vt).determinant().signum();
    let r = u * Matrix3::from_diagonal(&nalgebra::Vector3::new(1.0, 1.0, d)) * vt;
    mat3_from_rows([
        [r[(0, 0)], r[(0, 1)], r[(0, 2)]],
        [r[(1, 0)], r[(1, 1)], r[(1, 2)]],
        [r[(2, 0)], r[(2, 1)], r[(2, 2)]],
    ])
}
