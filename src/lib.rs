//! tgraph: a wgpu compute engine that trains the T-Graph head of sparse-view camera pose
//! estimation.
pub mod batch;
pub mod checkpoint;
pub mod error;
pub mod experiment;
pub mod geometry;
pub mod gpu;
pub mod head;
pub mod io;
pub mod ops;
pub mod params;
pub mod plot;
pub mod replay;
pub mod tape;
pub mod tensor;

pub use batch::{BatchLayout, Repr};
pub use error::{Error, Result};
pub use gpu::Engine;
pub use head::{FeatureGrad, Features, HeadConfig, StepOptions, StepOutput, TGraphHead};
pub use ops::adamw::AdamWConfig;
pub use ops::l1_loss::Reduction;
pub use tensor::Tensor;
