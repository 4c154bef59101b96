//! `tgraph experiment`: does a T-Graph branch help a baseline pose estimator?
//!
//! A synthetic stand-in for the paper's experiment section: seeded scenes (`scene`), image
//! stand-ins (`observe`), a Forge-2D-like baseline on the engine (`model`), training of
//! the variants `none`, `pair-t` and `relative-t` on identical data and evaluation with the
//! RelPose++ metrics per n (`run`), and the paper-style tables and JSON (`report`).
pub mod model;
pub mod observe;
pub mod report;
pub mod run;
pub mod scene;

pub use model::{Baseline, ModelConfig, PoseTargets};
pub use observe::ObserveConfig;
pub use run::{
    run_rig, EvalSet, ExperimentConfig, LossPoint, Progress, RigRun, SeedRun, TrainConfig, Trainer, Variant,
};
pub use scene::{RigChoice, Scene, SceneConfig, SceneSource, Split};
