//! Camera poses in the project's one convention (docs/spec.md §1): world-to-camera, OpenCV axes
//! (+x right, +y down, +z forward), column vectors, `x_c = R x_w + t`.
//!
//! Everything is `f64`; conversions from other conventions (PyTorch3D/CO3D, NeRF/OpenGL
//! camera-to-world, OpenCV camera-to-world) live here so that no other module has to know
//! about them.
//!
//! A note on glam: its matrices are stored column-major and `DMat3::from_cols(a, b, c)` takes
//! *columns*. A matrix written down row by row (as in a file or a paper) is built with
//! [`mat3_from_rows`], which transposes explicitly; `m.row(k)` reads row k back.
use crate::error::{Error, Result};
use glam::{DMat3, DMat4, DQuat, DVec3, DVec4};

/// Largest tolerated `max_ij |RᵀR − I|_ij` for a rotation matrix.
///
/// Poses typed into text files with 4–6 significant digits (KITTI, hand-made rigs) or stored
/// as f32 deviate from orthonormality by ~1e-7…1e-5; 1e-4 accepts those and still rejects
/// any matrix with a real scale or shear in it.
pub const ORTHONORMAL_TOLERANCE: f64 = 1e-4;

/// PyTorch3D → OpenCV axis flip `F = diag(-1, -1, 1)` (x left → right, y up → down).
pub const P3D_TO_OPENCV: DMat3 =
    DMat3::from_cols(DVec3::new(-1.0, 0.0, 0.0), DVec3::new(0.0, -1.0, 0.0), DVec3::new(0.0, 0.0, 1.0));

/// Builds a matrix from its rows (`rows[r][c]` is row r, column c).
pub fn mat3_from_rows(rows: [[f64; 3]; 3]) -> DMat3 {
    // from_cols_array_2d reads each inner array as a column, so transpose afterwards.
    DMat3::from_cols_array_2d(&rows).transpose()
}

/// The rows of a matrix (`out[r][c]` is row r, column c), the layout files use.
pub fn mat3_to_rows(m: DMat3) -> [[f64; 3]; 3] {
    m.transpose().to_cols_array_2d()
}

/// Rotation matrix of a quaternion given as (w, x, y, z); the quaternion is normalised first,
/// so a quaternion rounded in a text file still yields an exact rotation.
///
/// Fails on a non-finite or (near-)zero quaternion.
pub fn rotation_from_quaternion(w: f64, x: f64, y: f64, z: f64) -> Result<DMat3> {
    let q = [w, x, y, z];
    if let Some(k) = q.iter().position(|v| !v.is_finite()) {
        return Err(Error::NonFinite { what: "quaternion (w, x, y, z)".into(), index: k, value: q[k] });
    }
    let norm = (w * w + x * x + y * y + z * z).sqrt();
    if norm < 1e-12 {
        return Err(Error::Geometry(format!(
            "quaternion ({w}, {x}, {y}, {z}) has zero norm and is no rotation"
        )));
    }
    Ok(DMat3::from_quat(DQuat::from_xyzw(x / norm, y / norm, z / norm, w / norm)))
}

/// A camera pose: world-to-camera, OpenCV axes, `x_c = r * x_w + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// World-to-camera rotation.
    pub r: DMat3,
    /// World-to-camera translation (the world origin in camera coordinates).
    pub t: DVec3,
}

impl Default for Pose {
    fn default() -> Self {
        Pose::IDENTITY
    }
}

impl Pose {
    /// The camera at the world origin looking along +z.
    pub const IDENTITY: Pose = Pose { r: DMat3::IDENTITY, t: DVec3::ZERO };

    /// A pose from its world-to-camera rotation and translation.
    pub fn new(r: DMat3, t: DVec3) -> Self {
        Pose { r, t }
    }

    /// A pose from its world-to-camera rotation and its camera centre in the world
    /// (`t = −R C`).
    pub fn from_center(r: DMat3, center: DVec3) -> Self {
        Pose { r, t: -(r * center) }
    }

    /// A camera at `eye` looking at `target`, image "up" (−y) as close to `up` as possible.
    /// Returns `None` when `eye == target` or `up` is parallel to the viewing direction.
    pub fn look_at(eye: DVec3, target: DVec3, up: DVec3) -> Option<Self> {
        let z = (target - eye).try_normalize()?;
        // Right-handed OpenCV frame with y ≈ −up (image y points down): x = y × z = z × up.
        let x = z.cross(up).try_normalize()?;
        let y = z.cross(x);
        let r = mat3_from_rows([x.to_array(), y.to_array(), z.to_array()]);
        Some(Pose::from_center(r, eye))
    }

    /// Camera centre in world coordinates, `C = −Rᵀ t`.
    pub fn center(&self) -> DVec3 {
        -(self.r.transpose() * self.t)
    }

    /// Optical axis direction in the world, `d = Rᵀ e3` = the third row of R.
    pub fn axis(&self) -> DVec3 {
        self.r.row(2)
    }

    /// Maps a world point into this camera's coordinates.
    pub fn transform_point(&self, x_w: DVec3) -> DVec3 {
        self.r * x_w + self.t
    }

    /// The inverse map, camera coordinates → world.
    pub fn to_world(&self, x_c: DVec3) -> DVec3 {
        self.r.transpose() * (x_c - self.t)
    }

    /// The relative pose from this camera (i) to `other` (j): `R_ij = R_j R_iᵀ`,
    /// `t_ij = t_j − R_ij t_i`, so that `x_cj = R_ij x_ci + t_ij` (docs/spec.md §2).
    pub fn relative_to(&self, other: &Pose) -> Pose {
        let r_ij = other.r * self.r.transpose();
        Pose { r: r_ij, t: other.t - r_ij * self.t }
    }

    /// Converts a PyTorch3D / CO3D camera (row vectors, +x left, +y up:
    /// `X_cam = X_world R_p3d + T_p3d`) into this convention: `R = F R_p3dᵀ`, `t = F T_p3d`,
    /// `F = diag(-1, -1, 1)` (docs/spec.md §1).
    ///
    /// `r_p3d` must hold the PyTorch3D matrix as printed, i.e. `r_p3d.row(k)` = row k of
    /// the tensor `R[k, :]`; build it with [`mat3_from_rows`] from a nested list.
    pub fn from_pytorch3d(r_p3d: DMat3, t_p3d: DVec3) -> Self {
        // Row-vector X R + T is the column-vector Rᵀ X + T; then flip x and y.
        Pose { r: P3D_TO_OPENCV * r_p3d.transpose(), t: P3D_TO_OPENCV * t_p3d }
    }

    /// The inverse of [`Pose::from_pytorch3d`]: `(R_p3d, T_p3d)`.
    pub fn to_pytorch3d(&self) -> (DMat3, DVec3) {
        // F is its own inverse.
        ((P3D_TO_OPENCV * self.r).transpose(), P3D_TO_OPENCV * self.t)
    }

    /// From a 4×4 camera-to-world matrix with OpenCV camera axes (`[R_c2w | C]` on top).
    pub fn from_c2w_opencv(m: DMat4) -> Self {
        let r_c2w = DMat3::from_mat4(m);
        let c = m.w_axis.truncate();
        Pose::from_center(r_c2w.transpose(), c)
    }

    /// From a 4×4 camera-to-world matrix with OpenGL/NeRF camera axes (x right, y up,
    /// looking along −z): OpenCV axes are `c2w · diag(1, −1, −1, 1)`.
    pub fn from_c2w_opengl(m: DMat4) -> Self {
        let flip = DMat4::from_diagonal(DVec4::new(1.0, -1.0, -1.0, 1.0));
        Pose::from_c2w_opencv(m * flip)
    }

    /// The 4×4 camera-to-world matrix with OpenCV camera axes.
    pub fn to_c2w_opencv(&self) -> DMat4 {
        let r_c2w = self.r.transpose();
        DMat4::from_cols(
            r_c2w.x_axis.extend(0.0),
            r_c2w.y_axis.extend(0.0),
            r_c2w.z_axis.extend(0.0),
            self.center().extend(1.0),
        )
    }

    /// The pose seen from a world moved by the similarity `x' = s Q x + q` (s > 0, Q a
    /// rotation): same camera, coordinates scaled by s. Metrics must not change under it.
    pub fn transformed_world(&self, s: f64, q_rot: DMat3, q: DVec3) -> Pose {
        // x_c' = s x_c = s(R x + t) with x = Qᵀ(x' − q)/s  →  R' = R Qᵀ, t' = s t − R' q.
        let r = self.r * q_rot.transpose();
        Pose { r, t: s * self.t - r * q }
    }

    /// The largest element of `|RᵀR − I|`.
    pub fn orthonormality_error(&self) -> f64 {
        let m = self.r.transpose() * self.r - DMat3::IDENTITY;
        m.to_cols_array().iter().fold(0.0_f64, |acc, v| acc.max(v.abs()))
    }

    /// Checks that the pose is usable: all 12 numbers finite, `R` orthonormal within
    /// [`ORTHONORMAL_TOLERANCE`] and a proper rotation (`det R > 0`, no reflection).
    ///
    /// `index` names the camera in the error.
    pub fn validate(&self, index: usize) -> Result<()> {
        let rows = mat3_to_rows(self.r);
        for (r, row) in rows.iter().enumerate() {
            for (c, &v) in row.iter().enumerate() {
                if !v.is_finite() {
                    return Err(Error::NonFinite {
                        what: format!("pose of camera {index} (R[{r}][{c}])"),
                        index,
                        value: v,
                    });
                }
            }
        }
        for (k, v) in self.t.to_array().into_iter().enumerate() {
            if !v.is_finite() {
                return Err(Error::NonFinite {
                    what: format!("pose of camera {index} (t[{k}])"),
                    index,
                    value: v,
                });
            }
        }
        let deviation = self.orthonormality_error();
        // A NaN deviation (overflowing products of huge entries) is also a failure.
        if deviation.is_nan() || deviation > ORTHONORMAL_TOLERANCE {
            return Err(Error::NotOrthonormal { index, deviation, tolerance: ORTHONORMAL_TOLERANCE });
        }
        let det = self.r.determinant();
        if det <= 0.0 {
            return Err(Error::Geometry(format!(
                "rotation of camera {index} has determinant {det:.3} (a reflection, not a rotation)"
            )));
        }
        Ok(())
    }
}

/// Validates every pose; camera k of the slice is reported as `first_index + k`.
pub fn validate_poses(poses: &[Pose], first_index: usize) -> Result<()> {
    poses.iter().enumerate().try_for_each(|(k, p)| p.validate(first_index + k))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_roundtrip_and_meaning() {
        let rows = [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [7.0, 8.0, 9.0]];
        let m = mat3_from_rows(rows);
        assert_eq!(m.row(0), DVec3::new(1.0, 2.0, 3.0));
        assert_eq!(m * DVec3::X, DVec3::new(1.0, 4.0, 7.0));
        assert_eq!(mat3_to_rows(m), rows);
    }

    #[test]
    fn center_axis_and_look_at() {
        let p = Pose::look_at(DVec3::new(0.0, 0.0, -5.0), DVec3::ZERO, DVec3::Y).unwrap();
        assert!((p.center() - DVec3::new(0.0, 0.0, -5.0)).length() < 1e-12);
        assert!((p.axis() - DVec3::Z).length() < 1e-12);
        assert!((p.transform_point(DVec3::ZERO) - DVec3::new(0.0, 0.0, 5.0)).length() < 1e-12);
        // World up maps to image up, i.e. −y in OpenCV.
        assert!(p.transform_point(DVec3::Y).y < 0.0);
        p.validate(0).unwrap();
    }

    #[test]
    fn c2w_roundtrip() {
        let p = Pose::look_at(DVec3::new(1.0, 2.0, 3.0), DVec3::ZERO, DVec3::Z).unwrap();
        let q = Pose::from_c2w_opencv(p.to_c2w_opencv());
        assert!(p.r.abs_diff_eq(q.r, 1e-12) && (p.t - q.t).length() < 1e-12);
    }
}
