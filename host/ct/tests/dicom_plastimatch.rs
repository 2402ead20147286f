//! Debian's plastimatch as a second, foreign phantom source: `plastimatch
//! synth --pattern sphere` writes real DICOM CT series (axial and rotated)
//! with a sphere at a known centre; the loader must place it there. Without
//! plastimatch the tests print `skipped: ...`; NAVI_REQUIRE_PLASTIMATCH=1
//! makes them fail instead (`apt-get install plastimatch`).

use std::path::{Path, PathBuf};
use std::process::Command;

use nalgebra::Vector3;
use navi_ct::dicom::{load_series, scan_folder, DicomError};
use navi_ct::Volume;

fn plastimatch() -> bool {
    if Command::new("plastimatch")
        .arg("--version")
        .output()
        .is_ok()
    {
        return true;
    }
    assert!(
        std::env::var("NAVI_REQUIRE_PLASTIMATCH").as_deref() != Ok("1"),
        "NAVI_REQUIRE_PLASTIMATCH=1 but plastimatch is missing: apt-get install plastimatch"
    );
    println!("skipped: plastimatch missing (apt-get install plastimatch)");
    false
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("navi-ct-pm-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

const CENTER: &str = "10 -5 20";
const SPHERE: [&str; 14] = [
    "--pattern",
    "sphere",
    "--radius",
    "8",
    "--dim",
    "40 36 30",
    "--spacing",
    "1 1.5 2",
    "--background",
    "-1000",
    "--foreground",
    "0",
    "--output-type",
    "short",
];

fn synth(extra: &[&str]) -> std::process::Output {
    let out = Command::new("plastimatch")
        .arg("synth")
        .args(SPHERE)
        .args(["--center", CENTER])
        .args(if extra.contains(&"--origin") {
            &[][..]
        } else {
            &["--origin", "-20 -30 -10"][..]
        })
        .args(extra)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// The CT series of a plastimatch folder (it adds RTDOSE and RTSTRUCT).
fn load_ct(dir: &Path) -> Result<Volume, DicomError> {
    let scan = scan_folder(dir)?;
    let ct: Vec<_> = scan.series.iter().filter(|s| s.modality == "CT").collect();
    assert_eq!(ct.len(), 1, "{:?}", scan.series);
    load_series(dir, Some(&ct[0].series_uid))
}

/// Centroid (LPS mm) and count of the voxels above -500 HU.
fn sphere(v: &Volume) -> (Vector3<f64>, usize) {
    let mut sum = Vector3::zeros();
    let mut n = 0;
    for k in 0..v.dims[2] {
        for j in 0..v.dims[1] {
            for i in 0..v.dims[0] {
                if v.get(i, j, k).unwrap() > -500.0 {
                    sum += v.geometry.voxel_to_lps([i as f64, j as f64, k as f64]);
                    n += 1;
                }
            }
        }
    }
    (sum / n.max(1) as f64, n)
}

fn check_sphere(v: &Volume, what: &str) {
    let (c, n) = sphere(v);
    let want = Vector3::new(10.0, -5.0, 20.0);
    println!(
        "{what}: centroid {c:?} from {n} voxels, error {:.3} mm",
        (c - want).norm()
    );
    assert!(
        (c - want).norm() < 0.3,
        "{what}: sphere at {c:?}, want {want:?}"
    );
    // 4/3 pi 8^3 mm^3 over 3 mm^3 voxels = 715 voxels.
    assert!((650..780).contains(&n), "{what}: {n} voxels");
    let lo = v.hu.iter().cloned().fold(f32::INFINITY, f32::min);
    let hi = v.hu.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    assert_eq!((lo, hi), (-1000.0, 0.0), "{what}");
}

#[test]
fn axial_sphere_lands_at_its_centre() {
    if !plastimatch() {
        return;
    }
    let dir = scratch("axial");
    synth(&["--output-dicom", dir.to_str().unwrap()]);
    let v = load_ct(&dir).unwrap();
    assert_eq!(v.dims, [40, 36, 30]);
    assert_eq!(v.geometry.spacing_mm, [1.0, 1.5, 2.0]);
    assert!((v.geometry.origin_lps_mm - Vector3::new(-20.0, -30.0, -10.0)).norm() < 1e-9);
    check_sphere(&v, "axial");
    // The folder holds three series: without --series the loader lists them.
    let e = load_series(&dir, None).unwrap_err();
    assert!(
        matches!(&e, DicomError::SeveralSeries { series } if series.len() == 3),
        "{e}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn rotated_sphere_lands_at_its_centre() {
    if !plastimatch() {
        return;
    }
    for preset in ["rotated-1", "rotated-2", "rotated-3"] {
        // First pass: learn the axes; second: put the grid's centre on the
        // sphere so the rotated field of view holds all of it.
        let probe = scratch(preset);
        synth(&[
            "--direction-cosines",
            preset,
            "--output-dicom",
            probe.to_str().unwrap(),
        ]);
        let g = load_ct(&probe).unwrap().geometry;
        std::fs::remove_dir_all(&probe).unwrap();
        let half = [39.0 / 2.0, 35.0 / 2.0, 29.0 / 2.0];
        let o = Vector3::new(10.0, -5.0, 20.0)
            - g.i_dir_lps * (half[0] * g.spacing_mm[0])
            - g.j_dir_lps * (half[1] * g.spacing_mm[1])
            - g.k_dir_lps * (half[2] * g.spacing_mm[2]);
        let origin = format!("{} {} {}", o.x, o.y, o.z);
        let dir = scratch(preset);
        synth(&[
            "--direction-cosines",
            preset,
            "--origin",
            &origin,
            "--output-dicom",
            dir.to_str().unwrap(),
        ]);
        let v = load_ct(&dir).unwrap();
        assert!(
            (v.geometry.i_dir_lps - Vector3::x()).norm() > 0.1,
            "{preset} should be oblique"
        );
        check_sphere(&v, preset);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

#[test]
fn non_orthonormal_direction_cosines_are_refused() {
    if !plastimatch() {
        return;
    }
    let dir = scratch("sheared");
    // plastimatch writes the row direction (1, 0, 0.25): not a unit vector.
    synth(&[
        "--direction-cosines",
        "1 0 0 0 1 0 0.25 0 0.968246",
        "--output-dicom",
        dir.to_str().unwrap(),
    ]);
    let e = load_ct(&dir).unwrap_err();
    println!("sheared: {e}");
    assert!(matches!(e, DicomError::BadOrientation { .. }), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
