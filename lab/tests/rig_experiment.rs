//! `tgraph experiment --rig FILE` on rigs of any size: how a rig file's frames are split
//! (every part holds n views where the rig allows, else the largest n it holds), and short
//! experiments on a seeded 49-frame object rig in COLMAP form (n = 2..8) and on a smaller one.
mod common;

use common::{colmap_text, one_line_error, orbit_poses, text, tgraph, tum_text};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use tgraph_lab::experiment::{Dataset, ExperimentConfig, RigChoice};

/// Seed of the object rigs these tests write.
const RIG_SEED: u64 = 49;

/// A seeded object rig of `frames` cameras, written as `name` (COLMAP images.txt or TUM).
fn write_rig(dir: &Path, name: &str, frames: usize) -> PathBuf {
    let poses = orbit_poses(RIG_SEED, frames);
    let path = dir.join(name);
    let body = if name.ends_with("images.txt") { colmap_text(&poses) } else { tum_text(&poses) };
    std::fs::write(&path, body).unwrap();
    path
}

fn dataset(path: &Path, views: usize) -> tgraph::Result<Dataset> {
    let c = ExperimentConfig::quick();
    Dataset::with_views(&RigChoice::File(path.to_path_buf()), &c.scene, &c.observe, &c.data, views)
}

#[test]
fn every_part_of_a_rig_holds_the_views_it_can() {
    let dir = tempfile::tempdir().unwrap();
    // (frames, views asked, largest n every part holds, (train, validation, test) frames).
    let cases = [
        (49, 8, 8, (33, 8, 8)),
        (24, 8, 8, (8, 8, 8)),
        (20, 8, 6, (8, 6, 6)),
        (6, 8, 2, (2, 2, 2)),
        // 25 % held out already holds n = 5: the split stays proportional.
        (49, 5, 5, (37, 6, 6)),
        (200, 8, 8, (150, 25, 25)),
    ];
    for (frames, views, max_views, sizes) in cases {
        let path = write_rig(dir.path(), &format!("r{frames}-images.txt"), frames);
        let d = dataset(&path, views).unwrap();
        let s = d.rig_split.as_ref().unwrap();
        assert_eq!(d.max_views, max_views, "{frames} frames, {views} views");
        assert_eq!((s.train.len(), s.val.len(), s.test.len()), sizes, "{frames} frames, {views} views");
        let parts: Vec<BTreeSet<usize>> =
            [&s.train, &s.val, &s.test].iter().map(|p| p.iter().copied().collect()).collect();
        assert!(parts[0].is_disjoint(&parts[1]) && parts[0].is_disjoint(&parts[2]));
        assert!(parts[1].is_disjoint(&parts[2]));
        assert_eq!(parts.iter().map(|p| p.len()).sum::<usize>(), frames);
        // Every part gives batches of the largest n.
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(1);
        for p in [&d.train, &d.val, &d.test] {
            p.batch(max_views, 3, true, &mut rng).unwrap();
        }
    }
    // A trajectory of 49 frames is split in whole blocks and holds n = 8 too.
    let tum = write_rig(dir.path(), "groundtruth.txt", 49);
    let d = dataset(&tum, 8).unwrap();
    let s = d.rig_split.as_ref().unwrap();
    assert_eq!((d.max_views, s.block), (8, 6));
    assert!(s.val.len() >= 8 && s.test.len() >= 8 && s.train.len() >= 8, "{s:?}");
    for part in [&s.val, &s.test] {
        let blocks: BTreeSet<usize> = part.iter().map(|f| f / s.block).collect();
        let whole = blocks
            .iter()
            .all(|b| part.iter().filter(|f| *f / s.block == *b).count() == s.block.min(49 - b * s.block));
        assert!(whole, "a held-out block was cut: {part:?}");
    }
    // Fewer frames than a two-view sequence per part: an error naming the count.
    let small = write_rig(dir.path(), "r5-images.txt", 5);
    let e = dataset(&small, 8).unwrap_err().to_string();
    assert!(e.contains("the rig has 5 frames") && e.contains("at least 6"), "{e}");
}

fn experiment(rig: &Path, dir: &Path, extra: &[&str]) -> std::process::Output {
    let (json, plot) = (dir.join("r.json"), dir.join("r.png"));
    let mut args = vec!["experiment", "--rig", rig.to_str().unwrap(), "--steps", "2", "--seeds", "1"];
    args.extend(["--eval-sequences", "2", "--batch-size", "4", "--width", "16", "--layers", "1"]);
    args.extend(["--json", json.to_str().unwrap(), "--plot", plot.to_str().unwrap()]);
    args.extend(extra);
    tgraph(&args)
}

fn scored_views(dir: &Path, variant: &str) -> Vec<usize> {
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("r.json")).unwrap()).unwrap();
    let by_n = j["results"][variant].as_object().unwrap();
    let mut n: Vec<usize> = by_n.keys().map(|k| k.parse().unwrap()).collect();
    n.sort_unstable();
    n
}

#[test]
fn a_49_frame_object_rig_runs_n_2_to_8() {
    let dir = tempfile::tempdir().unwrap();
    let rig = write_rig(dir.path(), "images.txt", 49);
    let o = experiment(&rig, dir.path(), &["--variants", "none,pair-t"]);
    let err = text(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("49 frames split into train 33, validation 8, test 8 frames"), "{err}");
    assert!(!err.contains("too few frames"), "{err}");
    for v in ["none", "pair-t"] {
        assert_eq!(scored_views(dir.path(), v), (2..=8).collect::<Vec<_>>(), "{v}");
    }
    assert_eq!(&std::fs::read(dir.path().join("r.png")).unwrap()[1..4], b"PNG");
}

#[test]
fn a_small_rig_runs_the_largest_n_it_holds_and_views_sets_the_range() {
    let dir = tempfile::tempdir().unwrap();
    let rig = write_rig(dir.path(), "images.txt", 20);
    let o = experiment(&rig, dir.path(), &["--variants", "none"]);
    let err = text(&o.stderr);
    assert!(o.status.success(), "{err}");
    let said: Vec<&str> = err.lines().filter(|l| l.contains("too few frames")).collect();
    assert_eq!(
        said,
        ["rig ".to_string()
            + rig.to_str().unwrap()
            + ": too few frames for n = 8; running n = 2..6, the largest its parts hold"],
        "{err}"
    );
    assert_eq!(scored_views(dir.path(), "none"), (2..=6).collect::<Vec<_>>());
    // --views sets the range; within what the rig holds nothing is said.
    let o = experiment(&rig, dir.path(), &["--variants", "none", "--views", "3..5"]);
    let err = text(&o.stderr);
    assert!(o.status.success() && !err.contains("too few frames"), "{err}");
    assert_eq!(scored_views(dir.path(), "none"), vec![3, 4, 5]);
    // Bad input: one line each.
    let tiny = write_rig(dir.path(), "r5-images.txt", 5);
    let line = one_line_error(&experiment(&tiny, dir.path(), &[]));
    assert!(line.contains("the rig has 5 frames"), "{line}");
    for bad in ["1..4", "2..9", "5..3", "2-8"] {
        let line = one_line_error(&experiment(&rig, dir.path(), &["--views", bad]));
        assert!(line.contains("--views"), "{bad}: {line}");
    }
    let line = one_line_error(&experiment(&rig, dir.path(), &["--views", "7..8"]));
    assert!(line.contains("at most n = 6"), "{line}");
}
