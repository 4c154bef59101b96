//! The finite data of one rig: a family of templates split once into training templates and
//! unseen test templates, per template a fixed set of camera tracks whose observations are
//! generated once, and the sequences drawn from them.
//!
//! - `orbit` (CO3D's 41 / 10 categories): per training template `orbit_train_tracks`
//!   trajectories for training and `orbit_val_tracks` for validation (new instances of a
//!   known category); per test template `orbit_test_tracks` trajectories. A sequence is n
//!   random frames of one trajectory.
//! - `facade` (IMC's 10 / 8 scenes): each scene a fixed set of `facade_cameras` cameras; of a
//!   training scene, a share of the cameras is held out for validation; a test scene's
//!   cameras are all test cameras. A sequence is n random cameras of one scene.
//! - a rig file: one scene (a landmark cloud where the axes meet), its frames split into
//!   disjoint train, validation and test parts; a sequence is n frames of one part, at least
//!   the rig's minimum gap apart. There are no unseen templates (`test_templates` = 0).
//!
//! Every sequence gets its own random world similarity (poses only: observations do not
//! depend on it). The observations of a frame are the same every time it is drawn: the
//! data are finite, so a model can overfit them.
use super::observe::{input_dim, observe, ObserveConfig};
use super::scene::{
    cloud_template, facade_cameras, facade_template, object_template, orbit_track, randomise_world,
    rig_cloud, rig_frames, RigChoice, RigCloud, RigSplit, Scene, SceneConfig, MAX_VIEWS,
};
use glam::DVec3;
use rand::seq::index::sample;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::Arc;
use tgraph::geometry::pose::Pose;
use tgraph::geometry::rigs::{load_rig, Rig};
use tgraph::geometry::sample::{sample_sequences_from, SampleOptions};
use tgraph::{BatchLayout, Error, Result};

/// Sizes of the finite data (both synthetic rigs).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct DataConfig {
    /// Orbit: (training, unseen test) templates.
    pub orbit_split: (usize, usize),
    /// Facade: (training, unseen test) scenes.
    pub facade_split: (usize, usize),
    /// Orbit: trajectories per training template used for training.
    pub orbit_train_tracks: usize,
    /// Orbit: trajectories per training template held out for validation.
    pub orbit_val_tracks: usize,
    /// Orbit: trajectories per test template.
    pub orbit_test_tracks: usize,
    /// Orbit: frames per trajectory.
    pub orbit_frames: usize,
    /// Facade: cameras per scene.
    pub facade_cameras: usize,
    /// Facade: share of a training scene's cameras held out for validation.
    pub facade_val_share: f64,
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig {
            orbit_split: (41, 10),
            facade_split: (10, 8),
            orbit_train_tracks: 4,
            orbit_val_tracks: 1,
            orbit_test_tracks: 3,
            orbit_frames: 24,
            facade_cameras: 112,
            facade_val_share: 0.25,
        }
    }
}

impl DataConfig {
    /// Checks that every part can hold a sequence of [`MAX_VIEWS`] views.
    pub fn validate(&self) -> Result<()> {
        let (ot, oe) = self.orbit_split;
        let (ft, fe) = self.facade_split;
        if [ot, oe, ft, fe, self.orbit_train_tracks, self.orbit_val_tracks, self.orbit_test_tracks]
            .contains(&0)
        {
            return Err(Error::InvalidInput("template counts and tracks per template must be ≥ 1".into()));
        }
        if self.orbit_frames < MAX_VIEWS {
            return Err(Error::InvalidInput(format!("a trajectory needs at least {MAX_VIEWS} frames")));
        }
        if !(self.facade_val_share > 0.0 && self.facade_val_share < 1.0) {
            return Err(Error::InvalidInput("the facade validation share must lie in (0, 1)".into()));
        }
        let val = (self.facade_cameras as f64 * self.facade_val_share).round() as usize;
        if val < MAX_VIEWS || self.facade_cameras - val < MAX_VIEWS {
            return Err(Error::InvalidInput(format!(
                "{} facade cameras with a validation share of {} leave fewer than {MAX_VIEWS} in a part",
                self.facade_cameras, self.facade_val_share
            )));
        }
        Ok(())
    }
}

/// Fixed frames of one template: poses and their observations, generated once.
#[derive(Clone, Debug)]
pub struct Track {
    /// Template index: `0..train_templates` are training templates, the rest unseen.
    pub template: usize,
    /// Ground-truth poses of the frames (template frame).
    pub poses: Vec<Pose>,
    /// `[frames, D_in]` observations.
    pub observations: Vec<f32>,
    /// The scene centre.
    pub anchor: DVec3,
    /// Frames a sequence may use (all, or one part of a rig file's frames).
    pub frames: Vec<usize>,
}

/// How a part draws the frames of a sequence.
#[derive(Clone, Debug)]
enum Sampling {
    /// n distinct frames uniformly from a track.
    Uniform,
    /// A rig file's sampler (minimum gap between frames of a trajectory).
    Rig { rig: Arc<Rig>, gap: usize },
}

/// One part of the data (training, validation or test): tracks and how sequences are drawn.
#[derive(Clone, Debug)]
pub struct Part {
    /// The tracks; a sequence picks one uniformly.
    pub tracks: Vec<Track>,
    sampling: Sampling,
}

/// Which part of the data.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    /// Training tracks of the training templates.
    Train,
    /// Held-out tracks (cameras) of the training templates.
    Val,
    /// Tracks of the unseen test templates (a rig file: its test frames).
    Test,
}

/// The finite data of one rig.
#[derive(Clone, Debug)]
pub struct Dataset {
    choice: RigChoice,
    scene: SceneConfig,
    observe: ObserveConfig,
    data: DataConfig,
    views: usize,
    data_seed: u64,
    /// Training part.
    pub train: Part,
    /// Validation part (training templates, held-out tracks).
    pub val: Part,
    /// Test part (unseen templates).
    pub test: Part,
    /// Training templates.
    pub train_templates: usize,
    /// Unseen test templates (0 for a rig file).
    pub test_templates: usize,
    /// Observation width D_in.
    pub input_dim: usize,
    /// The largest n every part holds ([`MAX_VIEWS`] for the synthetic rigs).
    pub max_views: usize,
    /// How a rig file's frames were split (`None` for the synthetic rigs).
    pub rig_split: Option<RigSplit>,
}

/// Seed of every track's generation, mixed with the data seed (data version 3: the data
/// seed follows the model seed, so every seed draws its own templates, tracks and test
/// sequences).
const DATA_SEED: u64 = 0xda7a_5eed;

fn track_rng(data_seed: u64, template: usize, role: u64, k: usize) -> ChaCha8Rng {
    let z = super::scene::seeded_salt(DATA_SEED, data_seed)
        ^ (template as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ role.wrapping_mul(0xbf58_476d_1ce4_e5b9)
        ^ (k as u64).wrapping_mul(0x94d0_49bb_1331_11eb);
    ChaCha8Rng::seed_from_u64(z)
}

fn track_of(
    template: usize,
    scene: Scene,
    cfg: &SceneConfig,
    ocfg: &ObserveConfig,
    rng: &mut ChaCha8Rng,
) -> Track {
    let mut observations = Vec::with_capacity(scene.poses.len() * input_dim(cfg.landmarks));
    observe(&scene, cfg, ocfg, rng, &mut observations);
    let frames = (0..scene.poses.len()).collect();
    Track { template, poses: scene.poses, observations, anchor: scene.anchor, frames }
}

impl Dataset {
    /// Generates the data of `choice` (loads and splits a rig file for up to [`MAX_VIEWS`]
    /// views).
    pub fn new(
        choice: &RigChoice,
        scene: &SceneConfig,
        ocfg: &ObserveConfig,
        data: &DataConfig,
    ) -> Result<Dataset> {
        Self::with_views(choice, scene, ocfg, data, MAX_VIEWS)
    }

    /// Generates the data of `choice`; a rig file is split for sequences of up to `views`
    /// views, or the largest n it holds ([`Dataset::max_views`], see `scene::rig_frames`).
    /// The synthetic rigs do not depend on `views`.
    pub fn with_views(
        choice: &RigChoice,
        scene: &SceneConfig,
        ocfg: &ObserveConfig,
        data: &DataConfig,
        views: usize,
    ) -> Result<Dataset> {
        Self::generate(choice, scene, ocfg, data, views, 0)
    }

    /// The same data description realised with another data seed: new templates (their
    /// shapes, bumps, relief and slot displacements), new tracks and observations; a rig
    /// file keeps its frames and split and draws a new landmark cloud and noise.
    pub fn reseeded(&self, data_seed: u64) -> Result<Dataset> {
        if data_seed == self.data_seed {
            return Ok(self.clone());
        }
        Self::generate(&self.choice, &self.scene, &self.observe, &self.data, self.views, data_seed)
    }

    /// The data seed these data were generated with.
    pub fn data_seed(&self) -> u64 {
        self.data_seed
    }

    fn generate(
        choice: &RigChoice,
        scene: &SceneConfig,
        ocfg: &ObserveConfig,
        data: &DataConfig,
        views: usize,
        data_seed: u64,
    ) -> Result<Dataset> {
        scene.validate()?;
        ocfg.validate()?;
        data.validate()?;
        let m = scene.landmarks;
        let uniform = |tracks| Part { tracks, sampling: Sampling::Uniform };
        let mut rig_split = None;
        let (train, val, test, train_templates, test_templates) = match choice {
            RigChoice::Orbit => {
                let (nt, ne) = data.orbit_split;
                let (mut tr, mut va, mut te) = (Vec::new(), Vec::new(), Vec::new());
                for t in 0..nt + ne {
                    let tpl = object_template(t, m, scene.orbit_slot_jitter, data_seed);
                    let parts: [(&mut Vec<Track>, u64, usize); 2] = if t < nt {
                        [(&mut tr, 0, data.orbit_train_tracks), (&mut va, 1, data.orbit_val_tracks)]
                    } else {
                        [(&mut te, 2, data.orbit_test_tracks), (&mut Vec::new(), 3, 0)]
                    };
                    for (out, role, count) in parts {
                        for k in 0..count {
                            let mut rng = track_rng(data_seed, t, role, k);
                            let s = orbit_track(&tpl, scene, data.orbit_frames, &mut rng)?;
                            out.push(track_of(t, s, scene, ocfg, &mut rng));
                        }
                    }
                }
                (uniform(tr), uniform(va), uniform(te), nt, ne)
            }
            RigChoice::Facade => {
                let (nt, ne) = data.facade_split;
                let (mut tr, mut va, mut te) = (Vec::new(), Vec::new(), Vec::new());
                let n_val = (data.facade_cameras as f64 * data.facade_val_share).round() as usize;
                for t in 0..nt + ne {
                    let tpl = facade_template(t, m, scene.facade_slot_jitter, data_seed);
                    let mut rng = track_rng(data_seed, t, 4, 0);
                    let s = facade_cameras(&tpl, scene, data.facade_cameras, &mut rng)?;
                    let track = track_of(t, s, scene, ocfg, &mut rng);
                    if t < nt {
                        let (a, b) = split_track(&track, data.facade_cameras - n_val, m);
                        tr.push(a);
                        va.push(b);
                    } else {
                        te.push(track);
                    }
                }
                (uniform(tr), uniform(va), uniform(te), nt, ne)
            }
            RigChoice::File(path) => {
                let rig = load_rig(path)?;
                let split = rig_frames(&rig, views)?;
                let gap = split.gap;
                let RigCloud { center, radius: size } = rig_cloud(&rig);
                let tpl = cloud_template(m, data_seed);
                let landmarks = tpl.points.iter().map(|p| center + size * *p).collect();
                let s = Scene { poses: rig.poses.clone(), landmarks, normals: None, anchor: center };
                let mut rng = track_rng(data_seed, 0, 5, 0);
                let all = track_of(0, s, scene, ocfg, &mut rng);
                let rig = Arc::new(rig);
                let part = |frames: Vec<usize>| Part {
                    tracks: vec![Track { frames, ..all.clone() }],
                    sampling: Sampling::Rig { rig: rig.clone(), gap },
                };
                let parts = (part(split.train.clone()), part(split.val.clone()), part(split.test.clone()));
                rig_split = Some(split);
                (parts.0, parts.1, parts.2, 1, 0)
            }
        };
        Ok(Dataset {
            choice: choice.clone(),
            scene: scene.clone(),
            observe: ocfg.clone(),
            data: data.clone(),
            views,
            data_seed,
            train,
            val,
            test,
            train_templates,
            test_templates,
            input_dim: input_dim(m),
            max_views: rig_split.as_ref().map_or(MAX_VIEWS, |s| s.max_views),
            rig_split,
        })
    }

    /// The rig.
    pub fn choice(&self) -> &RigChoice {
        &self.choice
    }

    /// The scene parameters.
    pub fn scene_config(&self) -> &SceneConfig {
        &self.scene
    }

    /// One part.
    pub fn part(&self, split: Split) -> &Part {
        match split {
            Split::Train => &self.train,
            Split::Val => &self.val,
            Split::Test => &self.test,
        }
    }
}

/// A track's first `first` frames and the rest, as two tracks (facade train / validation).
fn split_track(t: &Track, first: usize, m: usize) -> (Track, Track) {
    let d = input_dim(m);
    let part = |r: std::ops::Range<usize>| Track {
        template: t.template,
        poses: t.poses[r.clone()].to_vec(),
        observations: t.observations[d * r.start..d * r.end].to_vec(),
        anchor: t.anchor,
        frames: (0..r.len()).collect(),
    };
    (part(0..first), part(first..t.poses.len()))
}

/// A batch of sequences ready for the GPU.
#[derive(Clone, Debug)]
pub struct Batch {
    /// `B` sequences of `n` cameras.
    pub layout: BatchLayout,
    /// `[N, D_in]`.
    pub observations: Vec<f32>,
    /// Ground truth, in each sequence's random world frame.
    pub poses: Vec<Pose>,
    /// Camera 0's distance to the scene centre, per sequence (the `mlp` host's normaliser).
    pub scales: Vec<f64>,
    /// The template of each sequence.
    pub templates: Vec<usize>,
}

impl Part {
    /// `b` sequences of `n` cameras each.
    pub fn batch(&self, n: usize, b: usize, random_world: bool, rng: &mut ChaCha8Rng) -> Result<Batch> {
        if !(2..=MAX_VIEWS).contains(&n) || b == 0 {
            return Err(Error::InvalidInput(format!(
                "batches hold B ≥ 1 sequences of 2..={MAX_VIEWS} views, asked for {b} × {n}"
            )));
        }
        if self.tracks.is_empty() {
            return Err(Error::InvalidInput("this part of the data has no tracks".into()));
        }
        let d = self.tracks[0].observations.len() / self.tracks[0].poses.len().max(1);
        let mut observations = Vec::with_capacity(n * b * d);
        let mut poses = Vec::with_capacity(n * b);
        let mut scales = Vec::with_capacity(b);
        let mut templates = Vec::with_capacity(b);
        for _ in 0..b {
            let track = &self.tracks[rng.random_range(0..self.tracks.len())];
            let frames: Vec<usize> = match &self.sampling {
                Sampling::Uniform => {
                    if track.frames.len() < n {
                        return Err(Error::InvalidInput(format!(
                            "a track has {} frames, fewer than n = {n}",
                            track.frames.len()
                        )));
                    }
                    sample(rng, track.frames.len(), n).into_iter().map(|i| track.frames[i]).collect()
                }
                Sampling::Rig { rig, gap } => {
                    let opts = SampleOptions { min_gap: Some(*gap), ..Default::default() };
                    let seqs = sample_sequences_from(rig, &track.frames, n..=n, 1, rng.random(), &opts)?;
                    seqs.into_iter()
                        .next()
                        .ok_or_else(|| Error::InvalidInput("the rig sampler gave no sequence".into()))?
                }
            };
            let mut ps: Vec<Pose> = frames.iter().map(|&f| track.poses[f]).collect();
            let mut anchor = track.anchor;
            if random_world {
                randomise_world(&mut ps, &mut anchor, rng);
            }
            scales.push((ps[0].center() - anchor).length());
            poses.extend(ps);
            for &f in &frames {
                observations.extend_from_slice(&track.observations[d * f..d * (f + 1)]);
            }
            templates.push(track.template);
        }
        Ok(Batch { layout: BatchLayout::uniform(b, n)?, observations, poses, scales, templates })
    }

    /// Share of visible landmark slots over all frames of the part.
    pub fn visible_share(&self) -> f64 {
        let (mut vis, mut all) = (0usize, 0usize);
        for t in &self.tracks {
            let d = t.observations.len() / t.poses.len().max(1);
            for &f in &t.frames {
                for flag in t.observations[d * f..d * (f + 1)].iter().skip(2).step_by(3) {
                    vis += (*flag > 0.5) as usize;
                    all += 1;
                }
            }
        }
        vis as f64 / all.max(1) as f64
    }
}
