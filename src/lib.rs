//! tgraph: a wgpu compute engine that trains the T-Graph head.
pub mod batch;
pub mod error;
pub mod geometry;

pub use batch::{BatchLayout, Repr};
pub use error::{Error, Result};
pub mod gpu;
pub mod ops;
pub mod tensor;

pub use gpu::Engine;
pub use tensor::Tensor;
