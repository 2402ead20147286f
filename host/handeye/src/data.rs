//! Pose records and the CSV formats of `navi handeye` and `navi pivot`.
//!
//! One row per pose; quaternions `qw,qx,qy,qz` (scalar first), positions in
//! mm. Blank lines and lines starting with `#` are skipped. Values are
//! written with Rust's shortest round-trip formatting, so a file written
//! and read back gives the same bits.

use crate::error::HandEyeError;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

/// One simultaneous recording: the tracker's pose of the tool (marker) in
/// the patient-reference frame and the robot's end-effector in its base.
/// Model: `tool_in_ref = base_in_ref * ee_in_base * tool_in_ee`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosePair {
    pub tool_in_ref: Isometry3<f64>,
    pub ee_in_base: Isometry3<f64>,
}

/// Header of the hand-eye pose CSV (issue 14).
pub const POSES_HEADER: &str = "tool_in_ref_qw,tool_in_ref_qx,tool_in_ref_qy,tool_in_ref_qz,\
tool_in_ref_x_mm,tool_in_ref_y_mm,tool_in_ref_z_mm,ee_in_base_qw,ee_in_base_qx,ee_in_base_qy,\
ee_in_base_qz,ee_in_base_x_mm,ee_in_base_y_mm,ee_in_base_z_mm";

/// Header of the pivot CSV: the pointer's pose in the tracker or reference frame.
pub const PIVOT_HEADER: &str = "tool_in_ref_qw,tool_in_ref_qx,tool_in_ref_qy,tool_in_ref_qz,\
tool_in_ref_x_mm,tool_in_ref_y_mm,tool_in_ref_z_mm";

/// A quaternion whose norm differs from 1 by more than this is refused
/// (rounding in a file is far smaller; a wrong column order is not).
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-3;

fn pose_from(v: &[f64], line: usize) -> Result<Isometry3<f64>, HandEyeError> {
    let q = Quaternion::new(v[0], v[1], v[2], v[3]);
    let norm = q.norm();
    if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(HandEyeError::BadQuaternion { line, norm });
    }
    Ok(Isometry3::from_parts(
        Translation3::new(v[4], v[5], v[6]),
        UnitQuaternion::from_quaternion(q),
    ))
}

fn push_pose(out: &mut String, p: &Isometry3<f64>) {
    let q = p.rotation.quaternion();
    let t = p.translation.vector;
    for v in [q.w, q.i, q.j, q.k, t.x, t.y, t.z] {
        if !out.is_empty() && !out.ends_with('\n') {
            out.push(',');
        }
        out.push_str(&format!("{v}"));
    }
}

/// Parses rows of `columns` numbers under `header` (which must be the first
/// non-comment line, exactly).
fn parse_rows(
    text: &str,
    header: &str,
    columns: usize,
) -> Result<Vec<(usize, Vec<f64>)>, HandEyeError> {
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
    match lines.next() {
        Some((_, h)) if h.replace(' ', "") == header => {}
        Some((n, h)) => {
            return Err(HandEyeError::Csv {
                line: n,
                reason: format!("header `{h}` is not the expected `{header}`"),
            })
        }
        None => {
            return Err(HandEyeError::Csv {
                line: 1,
                reason: format!("empty file; expected the header `{header}` and one row per pose"),
            })
        }
    }
    let mut rows = Vec::new();
    for (n, l) in lines {
        let v: Vec<f64> = l
            .split(',')
            .map(|s| s.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|e| HandEyeError::Csv {
                line: n,
                reason: format!("not a number ({e})"),
            })?;
        if v.len() != columns {
            return Err(HandEyeError::Csv {
                line: n,
                reason: format!("{} values, expected {columns}", v.len()),
            });
        }
        if !v.iter().all(|x| x.is_finite()) {
            return Err(HandEyeError::Csv {
                line: n,
                reason: "NaN or infinite value".into(),
            });
        }
        rows.push((n, v));
    }
    Ok(rows)
}

/// Reads the hand-eye pose CSV ([`POSES_HEADER`]).
pub fn parse_poses_csv(text: &str) -> Result<Vec<PosePair>, HandEyeError> {
    parse_rows(text, POSES_HEADER, 14)?
        .into_iter()
        .map(|(n, v)| {
            Ok(PosePair {
                tool_in_ref: pose_from(&v[0..7], n)?,
                ee_in_base: pose_from(&v[7..14], n)?,
            })
        })
        .collect()
}

/// Writes the hand-eye pose CSV.
pub fn poses_to_csv(poses: &[PosePair]) -> String {
    let mut out = String::from(POSES_HEADER);
    out.push('\n');
    for p in poses {
        let mut row = String::new();
        push_pose(&mut row, &p.tool_in_ref);
        push_pose(&mut row, &p.ee_in_base);
        out.push_str(&row);
        out.push('\n');
    }
    out
}

/// Reads the pivot CSV ([`PIVOT_HEADER`]).
pub fn parse_pivot_csv(text: &str) -> Result<Vec<Isometry3<f64>>, HandEyeError> {
    parse_rows(text, PIVOT_HEADER, 7)?
        .into_iter()
        .map(|(n, v)| pose_from(&v, n))
        .collect()
}

/// Writes the pivot CSV.
pub fn pivot_to_csv(poses: &[Isometry3<f64>]) -> String {
    let mut out = String::from(PIVOT_HEADER);
    out.push('\n');
    for p in poses {
        let mut row = String::new();
        push_pose(&mut row, p);
        out.push_str(&row);
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn csv_round_trips_bit_exactly() {
        let a = Isometry3::new(
            Vector3::new(1.5, -2.25, 1e3 / 7.0),
            Vector3::new(0.1, 0.2, -0.3),
        );
        let b = Isometry3::new(Vector3::new(400.0, 0.1, -3.0), Vector3::new(-1.0, 0.5, 2.0));
        let poses = vec![
            PosePair {
                tool_in_ref: a,
                ee_in_base: b
            };
            2
        ];
        let back = parse_poses_csv(&poses_to_csv(&poses)).unwrap();
        assert_eq!(back, poses);
    }

    #[test]
    fn bad_files_are_refused_with_the_line() {
        let bad_header = "qw,qx\n1,2\n";
        assert!(matches!(
            parse_poses_csv(bad_header),
            Err(HandEyeError::Csv { line: 1, .. })
        ));
        let short = format!("{POSES_HEADER}\n1,0,0,0,1,2,3\n");
        assert!(matches!(
            parse_poses_csv(&short),
            Err(HandEyeError::Csv { line: 2, .. })
        ));
        let nan = format!("{POSES_HEADER}\n1,0,0,0,1,2,NaN,1,0,0,0,1,2,3\n");
        assert!(matches!(
            parse_poses_csv(&nan),
            Err(HandEyeError::Csv { line: 2, .. })
        ));
        let quat = format!("# comment\n{POSES_HEADER}\n\n2,0,0,0,1,2,3,1,0,0,0,1,2,3\n");
        assert!(matches!(
            parse_poses_csv(&quat),
            Err(HandEyeError::BadQuaternion { line: 4, .. })
        ));
        assert!(matches!(parse_pivot_csv(""), Err(HandEyeError::Csv { .. })));
    }
}
