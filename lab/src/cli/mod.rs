//! One file per subcommand: its clap arguments and its `run`.
pub mod adapters;
pub mod bench;
pub mod experiment;
pub mod gpu;
pub mod metrics;
pub mod predict;
pub mod replay;
pub mod rig_stats;
pub mod targets;
