//! `tgraph experiment`: does a T-Graph branch help a host pose estimator, in the paper's
//! regime?
//!
//! Finite seeded data with unseen test templates (`scene`, `data`), image stand-ins
//! (`observe`), RelPose++ in miniature on the engine (`host`, in its normalised frame:
//! `frame`) and the per-camera baseline of the ablation (`model`), training of the variants
//! `none`, `pair-t` and `relative-t` on identical data with early stopping (`run`), the
//! pre-registered verdict (`verdict`), and the tables, JSON and plots (`report`).
pub mod data;
pub mod fit;
pub mod frame;
pub mod host;
pub mod model;
pub mod observe;
pub mod oracle;
pub mod plateau;
pub mod report;
pub mod run;
pub mod scene;
pub mod spread;
pub mod verdict;
pub mod workers;

pub use data::{Batch, DataConfig, Dataset, Split};
pub use host::{TransformerConfig, TransformerHost};
pub use model::{Baseline, ModelConfig, PoseTargets};
pub use observe::ObserveConfig;
pub use run::{
    run_rig, run_rigs, EvalSet, ExperimentConfig, FeatureTap, Host, HostKind, LossPoint, Progress, RigRun,
    SeedRun, TrainConfig, Trainer, Variant,
};
pub use scene::{RigChoice, Scene, SceneConfig};
