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
//! let engine = Engine::new()?; // WGPU_ADAPTER_NAME / WGPU_BACKEND, else the best adapter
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
pub mod batch;
pub mod checkpoint;
pub mod error;
pub mod geometry;
pub mod gpu;
pub mod head;
pub mod io;
pub mod layout_cache;
pub mod ops;
pub mod params;
pub mod tape;
pub mod tensor;

pub use batch::{BatchLayout, Repr};
pub use error::{Error, Phase, Result};
pub use gpu::Engine;
pub use head::{FeatureGrad, Features, HeadConfig, StepOptions, StepOutput, TGraphHead};
pub use ops::adamw::AdamWConfig;
pub use ops::l1_loss::Reduction;
pub use tensor::{Linear, Norm, Param, Tensor, TensorView};
