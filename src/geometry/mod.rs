//! CPU geometry: poses and conventions, rig loaders, sequence sampling, T-Graph targets,
//! evaluation metrics and rig statistics. Pure f64 math; no GPU dependency.
pub mod metrics;
pub mod pose;
pub mod rig_stats;
pub mod rigs;
pub mod sample;
pub mod targets;
pub mod tensors;

pub use metrics::{
    aggregate_by_n, sequence_metrics, umeyama, NMetrics, SequenceMetrics, Similarity, Thresholds,
};
pub use pose::Pose;
pub use rig_stats::{rig_stats, RigStats, RigStatsOptions};
pub use rigs::{load_rig, Rig, RigFormat, RigKind};
pub use sample::{sample_sequences, sample_sequences_from, SampleOptions};
pub use targets::{build_targets, pair_t, relative_t, PairT, TargetOptions, Targets};
