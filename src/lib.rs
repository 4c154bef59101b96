//! tgraph: a wgpu compute engine that trains the T-Graph head of sparse-view camera pose
//! estimation.
//!
//! T-Graph is a training branch beside a pose estimator's own head: for every pair of cameras
//! in a sequence it feeds the pair's features through a shared 6-layer MLP and regresses
//! their pairwise translation (relative-t or pair-t), adding an L1 loss to the host's loss.
//! A host training loop hands the head a batch of per-camera features (a host slice, or a
//! `wgpu::Buffer` on a device shared through [`Engine::from_device`]) with the targets built
//! from the ground-truth poses, and gets back the loss and dL/dfeatures; the head's own AdamW
//! update is applied in the same GPU submission.
//!
//! ```
//! use tgraph::geometry::targets::{build_targets, TargetOptions};
//! use tgraph::geometry::Pose;
//! use tgraph::{BatchLayout, Engine, FeatureGrad, Features, HeadConfig, Repr, StepOptions, TGraphHead};
//! use glam::DVec3;
//!
//! # fn main() -> tgraph::Result<()> {
//! let engine = Engine::new()?; // the best adapter (WGPU_BACKEND narrows the backends)
//! let mut head = TGraphHead::new(&engine, HeadConfig::new(16, 32, 16, Repr::PairT))?;
//!
//! // One sequence of 3 cameras around the origin, and its targets (row order of docs/spec.md §2).
//! let poses: Vec<Pose> = [0.0f64, 2.0, 4.0]
//!     .iter()
//!     .map(|a| Pose::look_at(DVec3::new(3.0 * a.cos(), 0.5, 3.0 * a.sin()), DVec3::ZERO, DVec3::Y).unwrap())
//!     .collect();
//! let layout = BatchLayout::uniform(1, 3)?;
//! let targets = build_targets(&poses, &layout, Repr::PairT, &TargetOptions::default())?;
//!
//! let features = vec![0.1f32; 3 * 16]; // [N, D] from the host model
//! let opts = StepOptions { read_loss: true, feature_grad: FeatureGrad::Host, ..Default::default() };
//! let out = head.step(&layout, Features::Host(&features), &targets.targets, &targets.mask, &opts)?;
//! let d_features = out.grad_features.unwrap(); // back-propagate this into the host model
//! assert_eq!(d_features.len(), features.len());
//! assert!(out.loss.unwrap().is_finite());
//! # Ok(())
//! # }
//! ```
//!
//! # The API on one page
//!
//! - **The head**: [`TGraphHead`] with its [`HeadConfig`]; one [`TGraphHead::step`] takes a
//!   [`BatchLayout`], [`Features`], targets and a mask under [`StepOptions`] and gives a
//!   [`StepOutput`]; [`Repr`] picks relative-t or pair-t, [`Reduction`] the loss's reduction,
//!   [`AdamWConfig`] the head's optimizer. Checkpoints: [`TGraphHead::save`] /
//!   [`TGraphHead::load`], and [`checkpoint`] for reading the official module's files.
//! - **The engine**: [`Engine`] (a device of its own, or a host's through
//!   [`Engine::from_device`]) with [`EngineOptions`]; [`gpu`] has adapter selection and
//!   [`gpu::Commands`], the recording of one submission.
//! - **A host model on the GPU**: [`Tape`] records [`Var`]s through the ops a host model uses
//!   (dense layers over a [`LinearParam`] of a [`ParamSet`], leaky ReLU, LayerNorm, ragged
//!   attention, the pair gather and embedding, L1 losses, a [`CustomLoss`]) and runs their
//!   backward; the kernels themselves, one module each, are in [`ops`].
//! - **Geometry**: [`geometry`] (poses, rigs, sampling, targets, RelPose++ metrics).
//! - **Files**: [`io`] (safetensors read/write, atomic writes).
//! - **Errors**: [`Error`], [`Phase`], [`Result`].
#![warn(missing_docs)]

mod batch;
pub mod checkpoint;
mod error;
pub mod geometry;
pub mod gpu;
mod grad_out;
mod head;
pub mod io;
mod layout_cache;
pub mod ops;
mod params;
mod tape;
mod tensor;

pub use batch::{num_pairs, pairs, BatchLayout, Repr};
pub use error::{Error, Phase, Result};
pub use gpu::{Engine, EngineOptions};
pub use grad_out::{GradMode, GradOut};
pub use head::{
    check_finite_slice, layer_sizes, tgraph_scales, FeatureGrad, Features, HeadConfig, HeadOptions,
    Reduction, StepOptions, StepOutput, TGraphHead, HEAD_VARS, LAYER_NAMES,
};
pub use layout_cache::LayoutCache;
pub use ops::adamw::AdamWConfig;
pub use ops::attention::SeqIndex;
pub use ops::l1_loss::LossRows;
pub use ops::pair_gather::{PairIndex, PairMode};
pub use params::{
    linear_tensors, norm_tensors, LinearParam, NamedTensor, NormParam, ParamSet, ParamSpec, TensorSource,
};
pub use tape::{CustomLoss, LossSpec, Tape, Var, Watched};
pub use tensor::{Linear, Norm, Param, Tensor, TensorView};

/// What this crate's own integration tests and benches reach below the API: kernel families,
/// their compilation and reflection, module choices. Not part of the API; no stability.
#[doc(hidden)]
pub mod internals {
    pub use crate::gpu::kernels::{Bind, Family, Kernel, KernelNeeds, ParamsLayout};
    pub use crate::ops::{family, FAMILIES};
}
