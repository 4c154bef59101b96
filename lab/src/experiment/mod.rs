//! `tgraph experiment`: does a T-Graph branch help a host pose estimator, in the paper's
//! regime?
//!
//! Finite seeded data with unseen test templates (`scene`, `data`), image stand-ins
//! (`observe`), RelPose++ in miniature on the engine (`host`, in its normalised frame:
//! `frame`) and the per-camera baseline of the ablation (`model`), training of the variants
//! `none`, `pair-t` and `relative-t` on identical data with early stopping (`config`,
//! `trainer`, `eval`; one seed's run: `seed_run`; every run on every rig: `scheduler`; the
//! λ = 0 check: `lambda_zero`), the pre-registered verdict (`verdict`), and the tables, JSON
//! and plots (`report`).
pub mod batches;
pub mod config;
pub mod data;
pub mod eval;
pub mod figures;
pub mod fit;
pub mod frame;
pub mod host;
pub mod lambda_zero;
pub mod model;
pub mod observe;
pub mod oracle;
pub mod plateau;
pub mod report;
pub mod scene;
pub mod scheduler;
pub mod seed_run;
pub mod spread;
pub mod trainer;
pub mod verdict;
pub mod workers;

pub use config::{ExperimentConfig, FeatureTap, HostKind, TrainConfig, Variant};
pub use data::{Batch, DataConfig, Dataset, Split};
pub use eval::EvalSet;
pub use host::{TransformerConfig, TransformerHost};
pub use model::{Baseline, ModelConfig, PoseTargets};
pub use observe::ObserveConfig;
pub use scene::{RigChoice, Scene, SceneConfig};
pub use scheduler::{run_rig, run_rigs, RigRun};
pub use seed_run::SeedRun;
pub use trainer::{Host, LossPoint, Progress, Trainer};
