//! The parity runner: replays a training run exported from PyTorch (features, offsets,
//! targets, mask, initial parameters and hyper-parameters in one safetensors file) and
//! writes what tgraph computes, in the same layout PyTorch's expected file uses. The input's
//! `repr` metadata states the representation; it is required.
//!
//! The replay itself lives in `tgraph-conformance` (shared with the browser's fixture
//! checks, which run it asynchronously); this module re-exports it for the `tgraph replay`
//! command and the lab's tests.
pub use tgraph_conformance::replay::{ReplayInput, ReplayOutput};
