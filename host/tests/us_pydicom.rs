//! The tracker on real ultrasound frames: the DICOM files of the PyPI
//! package pydicom-data, exported to PNG by
//! host/ultrasound/tests/python/dicom_frames.py. No ground truth: the
//! tracker must run without error, report every frame, and give plausible
//! output (detections and rejected candidates inside the image, radii
//! inside the interval); what it found is printed. Outside CI a missing
//! pydicom/pydicom-data skips with `skipped: pydicom missing`; with
//! NAVI_REQUIRE_PYDICOM=1 it fails.

use std::path::Path;
use std::process::{Command, Stdio};

const NAVI: &str = env!("CARGO_BIN_EXE_navi");

fn python() -> String {
    std::env::var("NAVI_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn pydicom_available() -> bool {
    Command::new(python())
        .args([
            "-c",
            "import pydicom, numpy; from pydicom.data import get_testdata_file; \
             assert get_testdata_file('US1_UNCR.dcm')",
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

#[test]
fn real_ultrasound_frames_are_tracked_without_error() {
    if !pydicom_available() {
        assert!(
            std::env::var("NAVI_REQUIRE_PYDICOM").as_deref() != Ok("1"),
            "NAVI_REQUIRE_PYDICOM=1 but pydicom, numpy or pydicom-data is missing: pip install pydicom pydicom-data numpy"
        );
        println!("skipped: pydicom missing (pip install pydicom pydicom-data numpy; NAVI_REQUIRE_PYDICOM=1 makes this fail)");
        return;
    }
    let dir = std::env::temp_dir().join(format!("navi-us-{}-dicom", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("ultrasound/tests/python/dicom_frames.py");
    let out = Command::new(python())
        .arg(&script)
        .arg("--out")
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "export failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let sets: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let sets = sets["sets"].as_array().unwrap();
    assert!(sets.len() >= 2, "{sets:?}");
    for s in sets {
        // US1 has no pixel spacing: 0.08 mm is assumed (a 3-4 cm linear
        // probe field over 480 px); ALOKA gives PhysicalDeltaX.
        let pixel_mm = s["pixel_mm"].as_f64().unwrap_or(0.08);
        let (w, h) = (s["width"].as_f64().unwrap(), s["height"].as_f64().unwrap());
        let (r1, r2) = (2.0, 8.0);
        let out = Command::new(NAVI)
            .args(["us", "track", "--json", "--pixel-mm"])
            .arg(pixel_mm.to_string())
            .arg("--radius-mm")
            .arg(format!("{r1},{r2}"))
            .arg("--images")
            .arg(s["dir"].as_str().unwrap())
            .output()
            .unwrap();
        let name = s["name"].as_str().unwrap();
        assert!(
            out.status.success(),
            "{name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let lines: Vec<serde_json::Value> = String::from_utf8(out.stdout)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        assert_eq!(lines.len() as u64, s["frames"].as_u64().unwrap(), "{name}");
        let inside = |c: &serde_json::Value| {
            let (u, v) = (c[0].as_f64().unwrap(), c[1].as_f64().unwrap());
            (0.0..w).contains(&u) && (0.0..h).contains(&v)
        };
        let (rmin, rmax) = (r1 / pixel_mm - 1e-6, r2 / pixel_mm + 1e-6);
        for l in &lines {
            let (c, r) = if l["center_px"].is_array() {
                (&l["center_px"], &l["radius_px"])
            } else if l["no_detection"]["center_px"].is_array() {
                (
                    &l["no_detection"]["center_px"],
                    &l["no_detection"]["radius_px"],
                )
            } else {
                continue;
            };
            assert!(inside(c), "{name}: outside the image: {l}");
            let r = r.as_f64().unwrap();
            assert!((rmin..=rmax).contains(&r), "{name}: radius {r}: {l}");
        }
        println!(
            "{name} ({w}x{h}, {pixel_mm:.3} mm/px, radius {r1}-{r2} mm): frame 0 -> {}",
            lines[0]
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
