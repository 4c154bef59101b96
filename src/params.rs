//! A model's parameters in one flat GPU buffer (plus gradients and AdamW moments of the same
//! layout), so one fused AdamW dispatch steps them all. Each named tensor keeps its PyTorch
//! shape and starts on a 64-element boundary; the zero padding stays zero under AdamW.
use crate::error::{Error, Result};
use crate::gpu::pool::GpuBuffer;
#[cfg(not(target_arch = "wasm32"))]
use crate::gpu::wait::block_on;
use crate::gpu::{Binding, Commands, Engine};
use crate::ops::adamw::{self, AdamWConfig};
use crate::tensor::{Linear, Norm, Param, TensorView};
use rand::Rng;
use std::sync::Arc;

const ALIGN: usize = 64;

/// A named host copy of one tensor: `(name, shape, data)`.
pub type NamedTensor = (String, Vec<usize>, Vec<f32>);

/// Supplies the data of each tensor when loading.
pub type TensorSource<'a> = &'a dyn Fn(&ParamSpec) -> Result<Vec<f32>>;

/// One named tensor of the flat buffer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ParamSpec {
    /// The official name (`block1.0.weight`, …).
    pub name: String,
    /// PyTorch shape: `[out, in]` for weights, `[out]` for biases.
    pub shape: Vec<usize>,
    /// Element offset in the flat buffer.
    pub offset: usize,
}

impl ParamSpec {
    /// Elements in the tensor.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    /// Whether it has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A linear layer's weight `[out, inp]` and bias `[1, out]` inside a [`ParamSet`]: views
/// on the values and, at the same offsets, on the gradients.
pub type LinearParam = Param<Linear>;

/// A LayerNorm's γ (`name.weight`) and β (`name.bias`), both `[1, d]`, inside a
/// [`ParamSet`]: views on the values and, at the same offsets, on the gradients.
pub type NormParam = Param<Norm>;

/// The parameters of one model, with their gradients and AdamW state on the GPU.
pub struct ParamSet {
    engine: Engine,
    specs: Vec<ParamSpec>,
    len: usize,
    pub(crate) values: Arc<GpuBuffer>,
    pub(crate) grads: Arc<GpuBuffer>,
    m: Arc<GpuBuffer>,
    v: Arc<GpuBuffer>,
    /// `[steps applied, last step's non-finite flag]` (u32), owned by the GPU.
    opt_state: Arc<GpuBuffer>,
    /// AdamW's per-step scalars for steps 1..=capacity, built for one configuration.
    table: Option<(Arc<GpuBuffer>, usize, AdamWConfig)>,
    /// AdamW steps recorded so far (an upper bound on the steps applied).
    submitted: u64,
}

impl std::fmt::Debug for ParamSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ParamSet").field("tensors", &self.specs.len()).field("len", &self.len).finish()
    }
}

/// Lays out `(name, shape)` tensors in order, each on a 64-element boundary.
pub fn layout(tensors: &[(String, Vec<usize>)]) -> (Vec<ParamSpec>, usize) {
    let mut off = 0;
    let mut specs = Vec::with_capacity(tensors.len());
    for (name, shape) in tensors {
        specs.push(ParamSpec { name: name.clone(), shape: shape.clone(), offset: off });
        off += shape.iter().product::<usize>().div_ceil(ALIGN) * ALIGN;
    }
    (specs, off.max(ALIGN))
}

/// `(name.weight [out, inp], name.bias [out])` for each linear layer.
pub fn linear_tensors(layers: &[(&str, usize, usize)]) -> Vec<(String, Vec<usize>)> {
    layers
        .iter()
        .flat_map(|&(name, inp, out)| {
            [(format!("{name}.weight"), vec![out, inp]), (format!("{name}.bias"), vec![out])]
        })
        .collect()
}

/// `(name.weight [d], name.bias [d])` for each LayerNorm (PyTorch's names and shapes).
pub fn norm_tensors(norms: &[(&str, usize)]) -> Vec<(String, Vec<usize>)> {
    norms
        .iter()
        .flat_map(|&(name, d)| [(format!("{name}.weight"), vec![d]), (format!("{name}.bias"), vec![d])])
        .collect()
}

impl ParamSet {
    /// Zero-initialised parameters with the given layout.
    pub fn zeros(engine: &Engine, tensors: &[(String, Vec<usize>)]) -> Result<ParamSet> {
        let (specs, len) = layout(tensors);
        let zeros = vec![0.0f32; len];
        Ok(ParamSet {
            engine: engine.clone(),
            specs,
            len,
            values: engine.upload_kept(&zeros)?,
            grads: engine.upload_kept(&zeros)?,
            m: engine.upload_kept(&zeros)?,
            v: engine.upload_kept(&zeros)?,
            opt_state: engine.upload_kept(&[0u32, 0u32])?,
            table: None,
            submitted: 0,
        })
    }

    /// PyTorch `nn.Linear` initialisation: weight and bias ~ U(−1/√in, 1/√in), drawn in
    /// tensor order from `rng`.
    pub fn init_linear_uniform(&mut self, rng: &mut impl Rng) -> Result<()> {
        let mut host = vec![0.0f32; self.len];
        for s in &self.specs {
            let fan_in = if s.shape.len() == 2 { s.shape[1] } else { self.fan_in_of_bias(s) };
            let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
            for x in &mut host[s.offset..s.offset + s.len()] {
                *x = rng.random_range(-bound..bound) as f32;
            }
        }
        self.engine.write(&self.values, 0, &host)
    }

    fn fan_in_of_bias(&self, bias: &ParamSpec) -> usize {
        let stem = bias.name.strip_suffix(".bias").unwrap_or(&bias.name);
        self.specs
            .iter()
            .find(|s| s.name == format!("{stem}.weight") && s.shape.len() == 2)
            .map(|s| s.shape[1])
            .unwrap_or(1)
    }

    /// Every tensor's name, shape and place, in order.
    pub fn specs(&self) -> &[ParamSpec] {
        &self.specs
    }
    /// The tensor named `name`.
    pub fn spec(&self, name: &str) -> Result<&ParamSpec> {
        self.specs
            .iter()
            .find(|s| s.name == name)
            .ok_or_else(|| Error::Checkpoint(format!("no parameter named {name:?}")))
    }
    /// Elements of the flat buffer (padding included).
    pub fn flat_len(&self) -> usize {
        self.len
    }
    /// Parameters (padding excluded).
    pub fn num_params(&self) -> usize {
        self.specs.iter().map(|s| s.len()).sum()
    }
    /// AdamW steps recorded so far; equals the steps applied unless some were refused.
    pub fn steps_submitted(&self) -> u64 {
        self.submitted
    }
    /// Forgets recorded steps whose submission failed or that were refused.
    pub(crate) fn set_steps_submitted(&mut self, n: u64) {
        self.submitted = n;
    }
    /// `(steps applied, whether the last step was refused for non-finite gradients)`,
    /// read from the GPU (waits for submitted work).
    #[cfg(not(target_arch = "wasm32"))]
    pub fn optimizer_state(&self) -> Result<(u64, bool)> {
        block_on(self.optimizer_state_async())
    }
    /// [`ParamSet::optimizer_state`] as a future.
    pub async fn optimizer_state_async(&self) -> Result<(u64, bool)> {
        let s: Vec<u32> = self.engine.read_async(&self.opt_state, 0, 2).await?;
        Ok((s[0] as u64, s[1] != 0))
    }
    /// The engine the buffers live on.
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// The linear layer `name` (`name.weight` `[out, inp]`, `name.bias` `[out]`).
    pub fn linear(&self, name: &str) -> Result<LinearParam> {
        let w = self.spec(&format!("{name}.weight"))?;
        let b = self.spec(&format!("{name}.bias"))?;
        let (out, inp) = match (w.shape.as_slice(), b.shape.as_slice()) {
            (&[out, inp], &[bo]) if bo == out => (out, inp),
            _ => {
                return Err(Error::shape(
                    format!("linear layer {name}"),
                    "weight [out, in] and bias [out]",
                    format!("{:?} and {:?}", w.shape, b.shape),
                ))
            }
        };
        let on = |buf: &Arc<GpuBuffer>| Linear {
            weight: TensorView::row_major(buf, w.offset, out, inp),
            bias: Some(TensorView::vector(buf, b.offset, out)),
        };
        Ok(Param { values: on(&self.values), grads: on(&self.grads) })
    }

    /// The LayerNorm `name` (`name.weight` = γ, `name.bias` = β, both `[d]`).
    pub fn norm(&self, name: &str) -> Result<NormParam> {
        let g = self.spec(&format!("{name}.weight"))?;
        let b = self.spec(&format!("{name}.bias"))?;
        if g.shape.len() != 1 || b.shape != g.shape {
            return Err(Error::shape(
                format!("layer norm {name}"),
                "weight [d] and bias [d]",
                format!("{:?} and {:?}", g.shape, b.shape),
            ));
        }
        let d = g.shape[0];
        let on = |buf: &Arc<GpuBuffer>| Norm {
            gain: TensorView::vector(buf, g.offset, d),
            bias: TensorView::vector(buf, b.offset, d),
        };
        Ok(Param { values: on(&self.values), grads: on(&self.grads) })
    }

    /// PyTorch `nn.LayerNorm` initialisation of the LayerNorm `name`: γ = 1, β = 0.
    pub fn init_norm(&self, name: &str) -> Result<()> {
        let p = self.norm(name)?.values;
        let d = p.width();
        self.engine.write(&self.values, (p.gain.offset * 4) as u64, &vec![1.0f32; d])?;
        self.engine.write(&self.values, (p.bias.offset * 4) as u64, &vec![0.0f32; d])
    }

    /// Records zeroing the gradients (every backward accumulates into them).
    pub fn zero_grads(&self, cmds: &mut Commands) {
        cmds.clear(Binding::whole(&self.grads));
    }

    /// Records one guarded AdamW step over every parameter: skipped on the GPU, leaving
    /// parameters, moments and the step count untouched, if any gradient is not finite.
    pub fn adamw_step(&mut self, cmds: &mut Commands, cfg: &AdamWConfig) -> Result<()> {
        let need = (self.submitted + 1) as usize;
        let rebuild = match &self.table {
            Some((_, cap, c)) => *cap < need || c != cfg,
            None => true,
        };
        if rebuild {
            // Grows geometrically, so the upload happens a handful of times in a long run.
            let cap = (2 * need).max(64);
            let t = self.engine.upload_kept(&adamw::table(cfg, cap as u64))?;
            self.table = Some((t, cap, *cfg));
        }
        let (table, cap, _) = self.table.as_ref().ok_or_else(|| Error::Readback("no AdamW table".into()))?;
        let whole = |buf: &Arc<GpuBuffer>| TensorView::vector(buf, 0, self.len);
        adamw::step(
            cmds,
            cfg,
            &adamw::AdamWTensors {
                theta: &whole(&self.values),
                grad: &whole(&self.grads),
                m: &whole(&self.m),
                v: &whole(&self.v),
            },
            &adamw::AdamWBuffers { state: &self.opt_state, table, table_len: *cap },
        )?;
        self.submitted += 1;
        Ok(())
    }

    async fn read(&self, buf: &Arc<GpuBuffer>) -> Result<Vec<f32>> {
        self.engine.read_async(buf, 0, self.len).await
    }

    /// Every tensor's values as `(name, shape, data)`, from one flat buffer read.
    fn named(&self, flat: &[f32]) -> Vec<NamedTensor> {
        self.specs
            .iter()
            .map(|s| (s.name.clone(), s.shape.clone(), flat[s.offset..s.offset + s.len()].to_vec()))
            .collect()
    }

    /// Every tensor's values, read back once the GPU is done with them.
    pub async fn values_async(&self) -> Result<Vec<NamedTensor>> {
        Ok(self.named(&self.read(&self.values).await?))
    }
    /// Every tensor's gradient, read back once the GPU is done with them.
    pub async fn grads_async(&self) -> Result<Vec<NamedTensor>> {
        Ok(self.named(&self.read(&self.grads).await?))
    }
    /// AdamW's `exp_avg` and `exp_avg_sq` per tensor.
    pub async fn moments_async(&self) -> Result<(Vec<NamedTensor>, Vec<NamedTensor>)> {
        Ok((self.named(&self.read(&self.m).await?), self.named(&self.read(&self.v).await?)))
    }
    /// The flat parameter buffer (padding included), for bitwise comparisons.
    pub async fn flat_values_async(&self) -> Result<Vec<f32>> {
        self.read(&self.values).await
    }

    /// The flat buffer image of per-name host tensors; every tensor must be present with its
    /// exact shape and finite values.
    fn flat_from(&self, get: TensorSource) -> Result<Vec<f32>> {
        let mut flat = vec![0.0f32; self.len];
        for s in &self.specs {
            let data = get(s)?;
            if data.len() != s.len() {
                return Err(Error::shape(&s.name, format!("{:?}", s.shape), data.len()));
            }
            if let Some((k, v)) = data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
                return Err(Error::NonFinite { what: s.name.clone(), index: k, value: *v as f64 });
            }
            flat[s.offset..s.offset + s.len()].copy_from_slice(&data);
        }
        Ok(flat)
    }

    /// Replaces the values only, keeping the AdamW moments and step count: for a host
    /// optimizer that owns the parameters and hands them back after each of its steps.
    /// Nothing changes unless every tensor is present, well-shaped and finite.
    pub fn set_values(&mut self, values: TensorSource) -> Result<()> {
        let flat = self.flat_from(values)?;
        self.engine.write(&self.values, 0, &flat)
    }

    /// Replaces values (and optionally the AdamW state) from per-name host tensors; every
    /// tensor must be present with its exact shape. Nothing changes unless all checks pass.
    pub fn load(
        &mut self,
        values: TensorSource,
        moments: Option<(TensorSource, TensorSource, u64)>,
    ) -> Result<()> {
        let fill = |get: TensorSource| self.flat_from(get);
        let v = fill(values)?;
        let mv = match moments {
            Some((m, vv, step)) => Some((fill(m)?, fill(vv)?, step)),
            None => None,
        };
        self.engine.write(&self.values, 0, &v)?;
        let (m, vv, step) = mv.unwrap_or_else(|| (vec![0.0; self.len], vec![0.0; self.len], 0));
        let step32 =
            u32::try_from(step).map_err(|_| Error::Checkpoint(format!("step {step} out of range")))?;
        self.engine.write(&self.m, 0, &m)?;
        self.engine.write(&self.v, 0, &vv)?;
        self.engine.write(&self.opt_state, 0, &[step32, 0u32])?;
        self.submitted = step;
        Ok(())
    }
}

// The blocking reads: native only, each a wrapper over its future.
#[cfg(not(target_arch = "wasm32"))]
impl ParamSet {
    /// Every tensor's values, read back (blocks).
    pub fn values(&self) -> Result<Vec<NamedTensor>> {
        block_on(self.values_async())
    }
    /// Every tensor's gradient, read back (blocks).
    pub fn grads(&self) -> Result<Vec<NamedTensor>> {
        block_on(self.grads_async())
    }
    /// AdamW's `exp_avg` and `exp_avg_sq` per tensor.
    pub fn moments(&self) -> Result<(Vec<NamedTensor>, Vec<NamedTensor>)> {
        block_on(self.moments_async())
    }
    /// The flat parameter buffer (padding included), for bitwise comparisons.
    pub fn flat_values(&self) -> Result<Vec<f32>> {
        block_on(self.flat_values_async())
    }
}
