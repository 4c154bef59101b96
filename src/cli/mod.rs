//! One file per subcommand: its clap arguments and its `run`.
pub mod metrics;
pub mod rig_stats;
pub mod targets;
