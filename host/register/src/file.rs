//! Files: the registration file `navi register` writes and `navi ct plan`
//! reads, and the point CSV the CLI takes.
//!
//! Registration file (JSON object):
//! `{"fixed_from_moving": [[4 numbers] x 4] (row-major homogeneous matrix),
//!   "fre_mm": f, "fre_per_marker_mm": [f, ...], "pairs": [[i, j], ...],
//!   "fixed_frame": "RCS", "moving_frame": "CT_LPS", "fle_mm": f | null}`.
//! `pairs` are (fixed index, moving index); readers may ignore everything
//! but `fixed_from_moving`, and unknown keys are accepted (the CLI's stdout
//! object is a registration file with extra keys).
//!
//! Point CSV: first line exactly `x_mm,y_mm,z_mm`, then one point per line,
//! three finite numbers; blank lines are skipped, a UTF-8 BOM and CR line
//! ends are accepted; anything else refuses with the line number.

use crate::rigid::PointRegistration;
use crate::Point;
use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};
use std::fmt;

/// Header of the point CSV.
pub const POINTS_CSV_HEADER: &str = "x_mm,y_mm,z_mm";

/// Why a point CSV was refused.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum PointsCsvError {
    BadHeader { found: String },
    BadRow { line: usize, reason: String },
}

impl fmt::Display for PointsCsvError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            PointsCsvError::BadHeader { found } => {
                write!(
                    f,
                    "line 1: header `{found}`, expected `{POINTS_CSV_HEADER}`"
                )
            }
            PointsCsvError::BadRow { line, reason } => write!(f, "line {line}: {reason}"),
        }
    }
}

impl std::error::Error for PointsCsvError {}

/// Parses a point CSV (see the module doc).
pub fn read_points_csv(text: &str) -> Result<Vec<Point>, PointsCsvError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut lines = text.lines().enumerate();
    let header = lines.next().map(|(_, l)| l.trim()).unwrap_or("");
    if header.replace(' ', "") != POINTS_CSV_HEADER {
        return Err(PointsCsvError::BadHeader {
            found: header.to_string(),
        });
    }
    let mut points = Vec::new();
    for (i, raw) in lines {
        let row = raw.trim();
        if row.is_empty() {
            continue;
        }
        let bad = |reason: String| PointsCsvError::BadRow {
            line: i + 1,
            reason,
        };
        let f: Vec<&str> = row.split(',').map(str::trim).collect();
        if f.len() != 3 {
            return Err(bad(format!(
                "{} fields, expected 3 ({POINTS_CSV_HEADER})",
                f.len()
            )));
        }
        let mut v = [0.0; 3];
        for (k, (o, s)) in v.iter_mut().zip(&f).enumerate() {
            let x: f64 = s
                .parse()
                .map_err(|_| bad(format!("`{s}` is not a number")))?;
            if !x.is_finite() {
                return Err(bad(format!(
                    "{} `{s}` is not finite",
                    ["x_mm", "y_mm", "z_mm"][k]
                )));
            }
            *o = x;
        }
        points.push(Point::new(v[0], v[1], v[2]));
    }
    Ok(points)
}

/// Why a registration file was refused.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum RegistrationFileError {
    Io {
        path: String,
        reason: String,
    },
    Json {
        reason: String,
    },
    /// `fixed_from_moving` is not a rigid transform.
    NotRigid {
        reason: String,
    },
}

impl fmt::Display for RegistrationFileError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            RegistrationFileError::Io { path, reason } => {
                write!(f, "cannot access {path}: {reason}")
            }
            RegistrationFileError::Json { reason } => {
                write!(f, "not a registration file: {reason}")
            }
            RegistrationFileError::NotRigid { reason } => write!(
                f,
                "fixed_from_moving is not a rigid transform ({reason}): re-run `navi register`"
            ),
        }
    }
}

impl std::error::Error for RegistrationFileError {}

/// The registration file (see the module doc for the JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RegistrationFile {
    /// Row-major 4x4 homogeneous matrix: p_fixed = M * [p_moving; 1].
    pub fixed_from_moving: [[f64; 4]; 4],
    pub fre_mm: f64,
    pub fre_per_marker_mm: Vec<f64>,
    /// (fixed index, moving index).
    pub pairs: Vec<[usize; 2]>,
    /// Name of the fixed frame ("RCS" for CT registration).
    pub fixed_frame: String,
    /// Name of the moving frame ("CT_LPS" for CT registration).
    pub moving_frame: String,
    /// The fiducial localisation error stated for the prediction, if any.
    pub fle_mm: Option<f64>,
    /// The matched fiducials in the moving frame (CT, LPS mm), in pair
    /// order: what the target registration error at any target is
    /// predicted from (`navi ct plan`). Empty in files from before.
    #[serde(default)]
    pub moving_mm: Vec<[f64; 3]>,
}

/// Largest deviation from an orthonormal rotation a file may have.
const RIGID_TOLERANCE: f64 = 1e-6;

impl RegistrationFile {
    /// The file for a registration.
    pub fn new(
        reg: &PointRegistration,
        fixed_frame: &str,
        moving_frame: &str,
        fle_mm: Option<f64>,
    ) -> Self {
        let m = reg.fixed_from_moving.to_homogeneous();
        let mut rows = [[0.0; 4]; 4];
        for (r, row) in rows.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = m[(r, c)];
            }
        }
        RegistrationFile {
            fixed_from_moving: rows,
            fre_mm: reg.fre_mm,
            fre_per_marker_mm: reg.fre_per_marker_mm.clone(),
            pairs: reg.pairs.iter().map(|&(i, j)| [i, j]).collect(),
            fixed_frame: fixed_frame.into(),
            moving_frame: moving_frame.into(),
            fle_mm,
            moving_mm: Vec::new(),
        }
    }

    /// Records the matched moving-frame fiducials (`moving[j]` for every
    /// pair `(i, j)`), so a reader can predict the error at its target.
    pub fn with_moving_fiducials(mut self, moving: &[nalgebra::Point3<f64>]) -> Self {
        self.moving_mm = self
            .pairs
            .iter()
            .filter_map(|&[_, j]| moving.get(j).map(|p| [p.x, p.y, p.z]))
            .collect();
        self
    }

    /// `fixed_from_moving` as a transform, refused unless it is rigid
    /// (finite, last row 0 0 0 1, rotation orthonormal within 1e-6, det +1).
    pub fn fixed_from_moving(&self) -> Result<Isometry3<f64>, RegistrationFileError> {
        let rows = &self.fixed_from_moving;
        if rows.iter().flatten().any(|v| !v.is_finite()) {
            return Err(RegistrationFileError::NotRigid {
                reason: "NaN or infinite entry".into(),
            });
        }
        let m = Matrix4::from_fn(|r, c| rows[r][c]);
        let last = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
        if last != [0.0, 0.0, 0.0, 1.0] {
            return Err(RegistrationFileError::NotRigid {
                reason: format!("last row {last:?}, expected [0, 0, 0, 1]"),
            });
        }
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
        if ortho > RIGID_TOLERANCE || r.determinant() < 0.0 {
            return Err(RegistrationFileError::NotRigid {
                reason: format!(
                    "rotation part off orthonormal by {ortho:.2e}, det {:.6}",
                    r.determinant()
                ),
            });
        }
        let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        Ok(Isometry3::from_parts(
            Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
            rotation,
        ))
    }

    /// Parses the JSON text and checks the transform.
    pub fn from_json(text: &str) -> Result<Self, RegistrationFileError> {
        let f: RegistrationFile =
            serde_json::from_str(text).map_err(|e| RegistrationFileError::Json {
                reason: e.to_string(),
            })?;
        f.fixed_from_moving()?;
        Ok(f)
    }

    /// Pretty JSON.
    pub fn to_json(&self) -> String {
        // A struct of numbers, strings and vectors always serialises.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Reads a file written by [`RegistrationFile::write`] (or the CLI).
    pub fn read(path: &std::path::Path) -> Result<Self, RegistrationFileError> {
        let text = std::fs::read_to_string(path).map_err(|e| RegistrationFileError::Io {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        Self::from_json(&text)
    }

    /// Writes the pretty JSON.
    pub fn write(&self, path: &std::path::Path) -> Result<(), RegistrationFileError> {
        std::fs::write(path, self.to_json() + "\n").map_err(|e| RegistrationFileError::Io {
            path: path.display().to_string(),
            reason: e.to_string(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rigid::register_paired;
    use nalgebra::Vector3;

    #[test]
    fn points_csv_accepts_and_refuses_with_line_numbers() {
        let p = read_points_csv("\u{feff}x_mm, y_mm, z_mm\r\n1,2,3\r\n\r\n-4.5,5e1,6\n").unwrap();
        assert_eq!(
            p,
            vec![Point::new(1.0, 2.0, 3.0), Point::new(-4.5, 50.0, 6.0)]
        );
        let cases = [
            ("x,y,z\n1,2,3\n", "line 1"),
            ("", "line 1"),
            ("x_mm,y_mm,z_mm\n1,2,3\n1,2\n", "line 3: 2 fields"),
            ("x_mm,y_mm,z_mm\n1,2,3\n\n1,a,3\n", "line 4: `a`"),
            ("x_mm,y_mm,z_mm\n1,inf,3\n", "line 2: y_mm"),
        ];
        for (text, needle) in cases {
            let e = read_points_csv(text).unwrap_err().to_string();
            assert!(e.contains(needle), "`{e}` should contain `{needle}`");
        }
    }

    #[test]
    fn registration_file_round_trip_and_checks() {
        let moving = vec![
            Point::new(0.0, 0.0, 0.0),
            Point::new(100.0, 0.0, 10.0),
            Point::new(0.0, 150.0, -20.0),
        ];
        let t = Isometry3::new(Vector3::new(1.0, 2.0, 3.0), Vector3::new(0.4, 0.5, 0.6));
        let fixed: Vec<Point> = moving.iter().map(|p| t * p).collect();
        let reg = register_paired(&fixed, &moving).unwrap();
        let file = RegistrationFile::new(&reg, "RCS", "CT_LPS", Some(0.5));
        let text = file.to_json();
        let v: serde_json::Value = serde_json::from_str(&text).unwrap();
        for key in [
            "fixed_from_moving",
            "fre_mm",
            "fre_per_marker_mm",
            "pairs",
            "fixed_frame",
            "moving_frame",
            "fle_mm",
        ] {
            assert!(v.get(key).is_some(), "{key} in {text}");
        }
        assert_eq!(v["pairs"][2], serde_json::json!([2, 2]));
        assert!(
            (v["fixed_from_moving"][0][3].as_f64().unwrap() - 1.0).abs() < 1e-9,
            "row-major"
        );
        let back = RegistrationFile::from_json(&text).unwrap();
        let iso = back.fixed_from_moving().unwrap();
        assert!((iso.to_homogeneous() - t.to_homogeneous()).abs().max() < 1e-9);
        let mut bad = file.clone();
        bad.fixed_from_moving[0][0] = 2.0;
        assert!(matches!(
            bad.fixed_from_moving(),
            Err(RegistrationFileError::NotRigid { .. })
        ));
        let mut mirror = file.clone();
        for row in mirror.fixed_from_moving.iter_mut().take(3) {
            row[0] = -row[0];
        }
        assert!(matches!(
            mirror.fixed_from_moving(),
            Err(RegistrationFileError::NotRigid { .. })
        ));
        assert!(matches!(
            RegistrationFile::from_json("{}"),
            Err(RegistrationFileError::Json { .. })
        ));
        let null_fle = text.replace("\"fle_mm\": 0.5", "\"fle_mm\": null");
        assert_eq!(RegistrationFile::from_json(&null_fle).unwrap().fle_mm, None);
    }
}
