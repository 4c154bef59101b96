//! The orbit rig: a centre-facing rig the tests make themselves, so that the default suite
//! needs no file from outside the repository. A seeded orbit of cameras around an object at
//! the origin — the kind of rig a turntable or a walk around an object gives (CO3D, the
//! instant-ngp fox) — written in each format the loaders read.
use glam::{DMat3, DQuat, DVec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use tgraph::geometry::pose::{mat3_to_rows, Pose};

/// Frames of the orbit rig.
pub const ORBIT_FRAMES: usize = 60;
/// Seed of the orbit rig.
pub const ORBIT_SEED: u64 = 2024;
/// Azimuth span of the orbit (degrees, centred on the +y side): a half orbit in front of the
/// object, so that axis angles between frames spread over 0–120° like a real capture's.
pub const ORBIT_AZIMUTH_SPAN_DEG: f64 = 120.0;

/// The orbit: frame k at azimuth k/(F−1) of the span (± a little), elevation 5–40° above the
/// equator, distance 4 ± 0.5, looking at a point within 0.3 of the origin, world +z up with a
/// small roll. Frames are in azimuth order, so the rig is also a plausible trajectory.
pub fn orbit_poses(seed: u64, frames: usize) -> Vec<Pose> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let span = ORBIT_AZIMUTH_SPAN_DEG.to_radians();
    (0..frames)
        .map(|k| {
            let u = if frames > 1 { k as f64 / (frames - 1) as f64 } else { 0.5 };
            let az = std::f64::consts::FRAC_PI_2 + span * (u - 0.5) + rng.random_range(-0.02..0.02);
            let el = rng.random_range(5.0f64..40.0).to_radians();
            let dist = rng.random_range(3.5..4.5);
            let eye = dist * DVec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin());
            let target = DVec3::new(
                rng.random_range(-0.3..0.3),
                rng.random_range(-0.3..0.3),
                rng.random_range(-0.3..0.3),
            );
            let up = DVec3::new(rng.random_range(-0.1..0.1), rng.random_range(-0.1..0.1), 1.0);
            Pose::look_at(eye, target, up).expect("an orbit camera never looks straight up")
        })
        .collect()
}

/// Unit quaternion (w, x, y, z) of a rotation matrix.
fn quat_wxyz(r: DMat3) -> [f64; 4] {
    let q = DQuat::from_mat3(&r).normalize();
    [q.w, q.x, q.y, q.z]
}

/// COLMAP `images.txt`: world-to-camera quaternion and translation, an empty points line per
/// image (the format's pitfall).
pub fn colmap_text(poses: &[Pose]) -> String {
    let mut s = String::from(
        "# Image list with two lines of data per image:\n\
         #   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n\
         #   POINTS2D[] as (X, Y, POINT3D_ID)\n",
    );
    for (k, p) in poses.iter().enumerate() {
        let [w, x, y, z] = quat_wxyz(p.r);
        s += &format!("{} {w} {x} {y} {z} {} {} {} 1 {}\n\n", k + 1, p.t.x, p.t.y, p.t.z, frame_name(k));
    }
    s
}

/// NeRF `transforms.json`: camera-to-world 4×4 with OpenGL camera axes.
pub fn nerf_text(poses: &[Pose]) -> String {
    let frames: Vec<serde_json::Value> = poses
        .iter()
        .enumerate()
        .map(|(k, p)| {
            // OpenGL axes: the OpenCV camera-to-world with its y and z columns negated.
            let m = p.to_c2w_opencv();
            let rows: Vec<[f64; 4]> = (0..4)
                .map(|r| {
                    let row = m.row(r);
                    [row.x, -row.y, -row.z, row.w]
                })
                .collect();
            serde_json::json!({ "file_path": frame_name(k), "transform_matrix": rows })
        })
        .collect();
    serde_json::to_string_pretty(&serde_json::json!({ "camera_angle_x": 0.8, "frames": frames }))
        .expect("JSON of numbers")
}

/// TUM `groundtruth.txt`: `timestamp tx ty tz qx qy qz qw`, camera-to-world.
pub fn tum_text(poses: &[Pose]) -> String {
    let mut s = String::from("# timestamp tx ty tz qx qy qz qw\n");
    for (k, p) in poses.iter().enumerate() {
        let c = p.center();
        let [w, x, y, z] = quat_wxyz(p.r.transpose());
        s += &format!("{:.4} {} {} {} {x} {y} {z} {w}\n", 1000.0 + 0.1 * k as f64, c.x, c.y, c.z);
    }
    s
}

/// KITTI `poses/XX.txt`: the 3×4 camera-to-world `[R | C]`, row-major.
pub fn kitti_text(poses: &[Pose]) -> String {
    let mut s = String::new();
    for p in poses {
        let (r, c) = (mat3_to_rows(p.r.transpose()), p.center().to_array());
        let fields: Vec<String> =
            (0..3).flat_map(|i| [r[i][0], r[i][1], r[i][2], c[i]]).map(|v| v.to_string()).collect();
        s += &fields.join(" ");
        s.push('\n');
    }
    s
}

/// The image name of frame k, as a capture would name it.
pub fn frame_name(k: usize) -> String {
    format!("images/{:04}.jpg", k + 1)
}

/// The orbit rig's files, written once per test process.
pub struct OrbitRig {
    pub poses: Vec<Pose>,
    pub colmap: PathBuf,
    pub nerf: PathBuf,
    pub tum: PathBuf,
    pub kitti: PathBuf,
}

/// Writes `text` to `path` through a file of this process and a rename, so test processes
/// that write the same rig at once never read a half-written file.
fn write_atomic(path: &Path, text: &str) {
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, text).expect("the test target dir is writable");
    std::fs::rename(&tmp, path).expect("the test target dir is writable");
}

/// The orbit rig ([`ORBIT_FRAMES`] frames, seed [`ORBIT_SEED`]) in all four formats, under
/// cargo's per-target scratch directory.
pub fn orbit_rig() -> &'static OrbitRig {
    static RIG: OnceLock<OrbitRig> = OnceLock::new();
    RIG.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("orbit-rig");
        std::fs::create_dir_all(&dir).expect("the test target dir is writable");
        let poses = orbit_poses(ORBIT_SEED, ORBIT_FRAMES);
        let rig = OrbitRig {
            colmap: dir.join("images.txt"),
            nerf: dir.join("transforms.json"),
            tum: dir.join("groundtruth.txt"),
            kitti: dir.join("00.txt"),
            poses,
        };
        write_atomic(&rig.colmap, &colmap_text(&rig.poses));
        write_atomic(&rig.nerf, &nerf_text(&rig.poses));
        write_atomic(&rig.tum, &tum_text(&rig.poses));
        write_atomic(&rig.kitti, &kitti_text(&rig.poses));
        rig
    })
}

/// The orbit rig's `transforms.json`, the file the CLI tests pass around.
pub fn orbit_path() -> &'static str {
    orbit_rig().nerf.to_str().expect("the scratch directory path is UTF-8")
}
