//! Rigid transforms as plain row-major 3x4 arrays for the hot loops, with validation.

use crate::fusion::error::{FusionError, Result};
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// A rigid transform `a_from_b` stored as rows `[r00 r01 r02 t0, r10 .. t1, r20 .. t2]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rigid {
    pub m: [[f64; 4]; 3],
}

impl Rigid {
    pub const IDENTITY: Rigid = Rigid {
        m: [
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 0.0],
        ],
    };

    /// Validates a row-major 4x4 as a rigid transform (finite, last row 0 0 0 1, R orthonormal with det +1).
    pub fn from_4x4(v: &[f64], arg: &str) -> Result<Rigid> {
        if v.len() != 16 {
            return Err(FusionError::input(
                arg,
                format!("expected 16 values of a 4x4 matrix, got {}", v.len()),
            ));
        }
        if let Some(bad) = v.iter().find(|x| !x.is_finite()) {
            return Err(FusionError::input(
                arg,
                format!("must be finite, found {bad}"),
            ));
        }
        let last = [v[12], v[13], v[14], v[15]];
        let want = [0.0, 0.0, 0.0, 1.0];
        if last.iter().zip(want).any(|(a, b)| (a - b).abs() > 1e-6) {
            return Err(FusionError::input(
                arg,
                format!("last row must be [0 0 0 1], got {last:?}"),
            ));
        }
        let r = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
        let det = r.determinant();
        let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
        if (det - 1.0).abs() > 1e-4 || ortho > 1e-4 {
            return Err(FusionError::input(
                arg,
                format!("rotation part must be orthonormal with det +1 (a rigid, invertible pose); got det {det:.6}, |RᵀR−I| {ortho:.2e}"),
            ));
        }
        Ok(Rigid {
            m: [
                [v[0], v[1], v[2], v[3]],
                [v[4], v[5], v[6], v[7]],
                [v[8], v[9], v[10], v[11]],
            ],
        })
    }

    /// Applies the transform in the documented order `R[i,0]*x + R[i,1]*y + R[i,2]*z + t[i]`.
    #[inline(always)]
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let m = &self.m;
        [
            m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2] + m[0][3],
            m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2] + m[1][3],
            m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2] + m[2][3],
        ]
    }

    #[must_use]
    pub fn inverse(&self) -> Rigid {
        let m = &self.m;
        let mut out = [[0.0; 4]; 3];
        for i in 0..3 {
            for j in 0..3 {
                out[i][j] = m[j][i];
            }
            out[i][3] = -(m[0][i] * m[0][3] + m[1][i] * m[1][3] + m[2][i] * m[2][3]);
        }
        Rigid { m: out }
    }

    /// `self * other` (apply `other` first).
    #[must_use]
    pub fn compose(&self, other: &Rigid) -> Rigid {
        let a = &self.m;
        let b = &other.m;
        let mut out = [[0.0; 4]; 3];
        for i in 0..3 {
            for j in 0..4 {
                let mut s = a[i][0] * b[0][j] + a[i][1] * b[1][j] + a[i][2] * b[2][j];
                if j == 3 {
                    s += a[i][3];
                }
                out[i][j] = s;
            }
        }
        Rigid { m: out }
    }

    /// The same transform as a nalgebra isometry (re-orthonormalised), for parry queries.
    pub fn to_isometry(&self) -> Isometry3<f64> {
        let m = &self.m;
        let r = Matrix3::new(
            m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2], m[2][0], m[2][1], m[2][2],
        );
        // `from_matrix_unchecked`: the matrix was validated as orthonormal; nalgebra's iterative
        // `from_matrix` stalls on exact half-turns.
        let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        Isometry3::from_parts(
            Translation3::from(Vector3::new(m[0][3], m[1][3], m[2][3])),
            rot,
        )
    }
}

/// Camera intrinsics fx, fy, cx, cy (OpenCV, pixel centres at integer coordinates).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    pub fn from_slice(v: &[f64], arg: &str) -> Result<Intrinsics> {
        match v {
            [fx, fy, cx, cy] if v.iter().all(|x| x.is_finite()) && *fx > 0.0 && *fy > 0.0 => {
                Ok(Intrinsics {
                    fx: *fx,
                    fy: *fy,
                    cx: *cx,
                    cy: *cy,
                })
            }
            _ => Err(FusionError::input(
                arg,
                format!("expected finite fx fy cx cy with fx, fy > 0, got {v:?}"),
            )),
        }
    }
}

/// Axis-aligned box `[min, max)` plus the table plane: the crop of step 2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    pub min: [f64; 3],
    pub max: [f64; 3],
    pub table_height: f64,
}

impl Workspace {
    pub fn new(min: [f64; 3], max: [f64; 3], table_height: f64) -> Result<Workspace> {
        if min.iter().chain(max.iter()).any(|x| !x.is_finite()) {
            return Err(FusionError::input(
                "workspace",
                format!("bounds must be finite, got min {min:?} max {max:?}"),
            ));
        }
        if (0..3).any(|i| min[i] >= max[i]) {
            return Err(FusionError::input(
                "workspace",
                format!("min must be < max on every axis, got min {min:?} max {max:?}"),
            ));
        }
        if !table_height.is_finite() {
            return Err(FusionError::input(
                "table_height",
                format!("must be finite, got {table_height}"),
            ));
        }
        Ok(Workspace {
            min,
            max,
            table_height,
        })
    }

    #[inline(always)]
    pub fn contains(&self, p: [f64; 3]) -> bool {
        p[0] >= self.min[0]
            && p[0] < self.max[0]
            && p[1] >= self.min[1]
            && p[1] < self.max[1]
            && p[2] >= self.min[2]
            && p[2] < self.max[2]
            && p[2] > self.table_height
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rot_z(a: f64, t: [f64; 3]) -> Vec<f64> {
        let (s, c) = a.sin_cos();
        vec![
            c, -s, 0.0, t[0], s, c, 0.0, t[1], 0.0, 0.0, 1.0, t[2], 0.0, 0.0, 0.0, 1.0,
        ]
    }

    #[test]
    fn inverse_undoes_transform() {
        let t = Rigid::from_4x4(&rot_z(0.7, [0.1, -0.2, 0.3]), "t").expect("rigid");
        let p = [0.3, 0.4, -0.5];
        let q = t.inverse().apply(t.apply(p));
        for i in 0..3 {
            assert!((p[i] - q[i]).abs() < 1e-12);
        }
        let id = t.compose(&t.inverse());
        assert!((id.m[0][0] - 1.0).abs() < 1e-12 && id.m[0][3].abs() < 1e-12);
    }

    #[test]
    fn rejects_non_rigid() {
        let mut v = rot_z(0.2, [0.0; 3]);
        v[0] *= 2.0;
        assert!(matches!(
            Rigid::from_4x4(&v, "pose"),
            Err(FusionError::Input { .. })
        ));
        let mut v = rot_z(0.2, [0.0; 3]);
        v[3] = f64::NAN;
        assert!(Rigid::from_4x4(&v, "pose").is_err());
        let zeros = vec![0.0; 16];
        assert!(Rigid::from_4x4(&zeros, "pose").is_err());
    }

    #[test]
    fn workspace_is_half_open_and_drops_table() {
        let w = Workspace::new([0.0; 3], [1.0; 3], 0.1).expect("box");
        assert!(w.contains([0.0, 0.0, 0.5]));
        assert!(!w.contains([1.0, 0.5, 0.5]));
        assert!(!w.contains([0.5, 0.5, 0.1]));
        assert!(Workspace::new([0.0; 3], [0.0, 1.0, 1.0], 0.0).is_err());
    }
}
