//! The T-Graph head written in plain Burn ops, with PyTorch's AdamW: the reference the parity
//! test and the benchmark compare [`crate::TGraphLoss`] with. It follows docs/spec.md §3–§5 (the
//! official 6-layer MLP on explicit pair rows, the L1 loss with the `k_s` scaling of each
//! sequence, `torch.optim.AdamW`).
use burn::tensor::activation::leaky_relu;
use burn::tensor::{Device, Int, Tensor, TensorData};
use tgraph::LAYER_NAMES;
use tgraph::{AdamWConfig, BatchLayout, HeadConfig, Reduction, Repr};

use crate::{Error, Result};

/// A batch in the reference's form: the two cameras of every row, the targets and the
/// per-row weight `mask · k_s / (3 r_s B)` (mean) or `mask · k_s` (sum).
pub struct PlainBatch {
    first: Tensor<1, Int>,
    second: Tensor<1, Int>,
    targets: Tensor<2>,
    weight: Tensor<2>,
    rows: usize,
}

impl PlainBatch {
    pub fn new(
        layout: &BatchLayout,
        config: &HeadConfig,
        targets: &[f32],
        mask: &[f32],
        device: &Device,
    ) -> Result<PlainBatch> {
        let off = layout.offsets();
        let b = off.len() - 1;
        let (mut first, mut second, mut weight) = (Vec::new(), Vec::new(), Vec::new());
        for s in 0..b {
            let (a, n) = (off[s], off[s + 1] - off[s]);
            let pairs = n * (n - 1) / 2;
            let r = match config.repr {
                Repr::RelativeT => pairs,
                Repr::PairT => 2 * pairs,
            };
            let k = n as f64 / r as f64;
            let w = match config.reduction {
                Reduction::Mean => k / (3.0 * r as f64 * b as f64),
                Reduction::Sum => k,
            };
            for j in 1..n {
                for i in 0..j {
                    let rows: &[(usize, usize)] = match config.repr {
                        Repr::RelativeT => &[(i, j)],
                        Repr::PairT => &[(i, j), (j, i)],
                    };
                    for &(p, q) in rows {
                        first.push((a + p) as i64);
                        second.push((a + q) as i64);
                        weight.push(w);
                    }
                }
            }
        }
        let rows = first.len();
        if targets.len() != 3 * rows || mask.len() != rows {
            return Err(Error::InvalidInput(format!(
                "targets [{}] and mask [{}] for {rows} rows",
                targets.len(),
                mask.len()
            )));
        }
        let weight: Vec<f32> = weight.iter().zip(mask).map(|(w, m)| (w * *m as f64) as f32).collect();
        Ok(PlainBatch {
            first: Tensor::from_data(TensorData::new(first, [rows]), device),
            second: Tensor::from_data(TensorData::new(second, [rows]), device),
            targets: Tensor::from_data(TensorData::new(targets.to_vec(), [rows, 3]), device),
            weight: Tensor::from_data(TensorData::new(weight, [rows, 1]), device),
            rows,
        })
    }

    pub fn rows(&self) -> usize {
        self.rows
    }
}

/// The AdamW moments of one tensor.
#[derive(Default)]
pub struct AdamWState<const D: usize> {
    m: Option<Tensor<D>>,
    v: Option<Tensor<D>>,
}

impl<const D: usize> AdamWState<D> {
    /// `torch.optim.AdamW` (amsgrad off) at step `t ≥ 1`: `p` updated with gradient `g`,
    /// operation by operation as torch's single-tensor code (docs/spec.md §5). Returns the new
    /// value as a fresh trainable leaf.
    pub fn step(&mut self, p: Tensor<D>, g: Tensor<D>, cfg: &AdamWConfig, t: u64) -> Tensor<D> {
        let p = p.inner();
        let g = g.inner();
        let m0 = self.m.take().unwrap_or_else(|| g.zeros_like());
        let v0 = self.v.take().unwrap_or_else(|| g.zeros_like());
        let p = p.mul_scalar((1.0 - cfg.lr * cfg.weight_decay) as f32);
        // exp_avg.lerp_(grad, 1 - β1)
        let m = m0.clone() + (g.clone() - m0).mul_scalar((1.0 - cfg.beta1) as f32);
        let v = v0.mul_scalar(cfg.beta2 as f32) + (g.clone() * g).mul_scalar((1.0 - cfg.beta2) as f32);
        let bc1 = 1.0 - cfg.beta1.powi(t as i32);
        let bc2 = 1.0 - cfg.beta2.powi(t as i32);
        let step_size = cfg.lr / bc1;
        let denom = v.clone().sqrt().div_scalar(bc2.sqrt() as f32).add_scalar(cfg.eps as f32);
        let p = p - (m.clone() / denom).mul_scalar(step_size as f32);
        self.m = Some(m);
        self.v = Some(v);
        p.autodiff().require_grad()
    }
}

/// A trainable tensor and its AdamW moments.
pub struct Param<const D: usize> {
    pub value: Tensor<D>,
    state: AdamWState<D>,
}

impl<const D: usize> Param<D> {
    /// A trainable parameter (on an autodiff device).
    pub fn new(value: Tensor<D>) -> Self {
        Param { value: value.require_grad(), state: AdamWState { m: None, v: None } }
    }

    pub fn adamw(&mut self, g: Tensor<D>, cfg: &AdamWConfig, t: u64) {
        self.value = self.state.step(self.value.clone(), g, cfg, t);
    }
}

/// The head in plain Burn ops: weights `[out, in]` (PyTorch's layout) and biases.
pub struct PlainHead {
    pub config: HeadConfig,
    pub weights: Vec<Param<2>>,
    pub biases: Vec<Param<1>>,
    steps: u64,
}

impl PlainHead {
    /// The same parameters as `head` (read back once), on `device` (an autodiff device).
    pub fn from_tgraph(head: &tgraph::TGraphHead, device: &Device) -> Result<PlainHead> {
        let values = head.params().values()?;
        let get = |name: String| {
            values
                .iter()
                .find(|(n, _, _)| *n == name)
                .ok_or_else(|| Error::InvalidInput(format!("the head has no {name}")))
        };
        let (mut weights, mut biases) = (Vec::new(), Vec::new());
        for layer in LAYER_NAMES {
            let (_, shape, w) = get(format!("{layer}.weight"))?;
            let (_, _, b) = get(format!("{layer}.bias"))?;
            weights.push(Param::new(Tensor::from_data(
                TensorData::new(w.clone(), [shape[0], shape[1]]),
                device,
            )));
            biases.push(Param::new(Tensor::from_data(TensorData::new(b.clone(), [b.len()]), device)));
        }
        Ok(PlainHead { config: head.config().clone(), weights, biases, steps: 0 })
    }

    fn linear(&self, x: Tensor<2>, k: usize) -> Tensor<2> {
        x.matmul(self.weights[k].value.clone().transpose()) + self.biases[k].value.clone().unsqueeze::<2>()
    }

    /// The pair rows' predictions `[R, 3]` (pair-t rows include the `+ e3`).
    pub fn predict(&self, features: Tensor<2>, batch: &PlainBatch) -> Tensor<2> {
        let slope = self.config.negative_slope;
        let x = Tensor::cat(
            vec![features.clone().select(0, batch.first.clone()), features.select(0, batch.second.clone())],
            1,
        );
        let e = self.linear(x, 0);
        let h = self.linear(leaky_relu(self.linear(leaky_relu(e, slope), 1), slope), 2);
        let h = h.clone() + self.linear(leaky_relu(self.linear(leaky_relu(h, slope), 3), slope), 4);
        let y = self.linear(leaky_relu(h, slope), 5);
        match self.config.repr {
            Repr::RelativeT => y,
            Repr::PairT => {
                let e3 = Tensor::<2>::from_data(TensorData::new(vec![0.0f32, 0.0, 1.0], [1, 3]), &y.device());
                y + e3
            }
        }
    }

    /// `λ · L_T-Graph` `[1]` (λ = `config.loss_weight`).
    pub fn loss(&self, features: Tensor<2>, batch: &PlainBatch) -> Tensor<1> {
        let y = self.predict(features, batch);
        ((y - batch.targets.clone()).abs() * batch.weight.clone())
            .sum()
            .mul_scalar(self.config.loss_weight as f32)
    }

    /// One AdamW step of every parameter from the gradients of the last backward.
    pub fn update(&mut self, grads: &burn::tensor::Gradients) -> Result<()> {
        self.steps += 1;
        let cfg = self.config.adamw;
        for (k, p) in self.weights.iter_mut().enumerate() {
            let g = p
                .value
                .grad(grads)
                .ok_or_else(|| Error::InvalidInput(format!("no gradient for layer {k}")))?;
            p.adamw(g, &cfg, self.steps);
        }
        for (k, p) in self.biases.iter_mut().enumerate() {
            let g = p
                .value
                .grad(grads)
                .ok_or_else(|| Error::InvalidInput(format!("no gradient for bias {k}")))?;
            p.adamw(g, &cfg, self.steps);
        }
        Ok(())
    }
}
