//! The tgraph lab: everything around the engine that an embedder does not need — the
//! T-Graph experiment (does the branch help a pose estimator?), the kernel and step
//! benchmark, the PyTorch parity runner, PNG plots — and the `tgraph` command line built on
//! them. The engine itself is the `tgraph` crate.
pub mod bench;
pub mod experiment;
pub mod plot;
pub mod replay;
