//! OpenCV as the peer of the calibration (issue 12): on the same rendered
//! images, OpenCV's findCirclesGrid + calibrateCamera (CALIB_THIN_PRISM_MODEL)
//! against ours, both measured against the ground truth the same way
//! (tests/python/calib_opencv.py, navi_fluoro::eval). Ours must be at least
//! as good in reprojection RMS, projection error against the truth, the
//! distortion field and the focal lengths and principal point.
//!
//! Needs python3 with opencv-python-headless and numpy; skipped with the
//! reason when missing unless NAVI_REQUIRE_OPENCV=1 (CI), then it fails.

use navi_fluoro::calib::{calibrate_dir, CalibOptions};
use navi_fluoro::eval::{camera_errors, CameraErrors};
use navi_fluoro::render::{render_to_dir, RenderConfig};
use std::path::Path;
use std::process::Command;

const SCRIPT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/calib_opencv.py");

fn opencv_available() -> Result<(), String> {
    let out = Command::new("python3")
        .args(["-c", "import cv2, numpy; print(cv2.__version__)"])
        .output()
        .map_err(|e| format!("python3 not runnable ({e})"))?;
    if out.status.success() {
        Ok(())
    } else {
        Err("python3 has no cv2/numpy (pip install opencv-python-headless numpy)".into())
    }
}

fn f(v: &serde_json::Value, k: &str) -> f64 {
    v[k].as_f64()
        .unwrap_or_else(|| panic!("OpenCV output lacks {k}: {v}"))
}

fn k_err(e: &CameraErrors) -> f64 {
    e.fx_px.max(e.fy_px).max(e.cx_px).max(e.cy_px)
}

fn compare(dir: &Path, seed: u64) {
    let cfg = RenderConfig::bench(seed);
    let truth = render_to_dir(&cfg, dir).unwrap();
    let out = Command::new("python3")
        .arg(SCRIPT)
        .arg(dir)
        .output()
        .expect("python3 runs");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let cv: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("JSON from calib_opencv.py");
    assert!(cv.get("error").is_none(), "OpenCV failed: {cv}");

    let full = calibrate_dir(dir, &cfg.pattern, &CalibOptions::default()).unwrap();
    let same = calibrate_dir(dir, &cfg.pattern, &CalibOptions::opencv_equivalent()).unwrap();
    let ef = camera_errors(&full.camera, &truth.camera, &cfg.pattern);
    let es = camera_errors(&same.camera, &truth.camera, &cfg.pattern);
    let cv_k = f(&cv, "fx_px")
        .max(f(&cv, "fy_px"))
        .max(f(&cv, "cx_px"))
        .max(f(&cv, "cy_px"));
    println!(
        "seed {seed}: {} views, OpenCV {}",
        truth.images.len(),
        cv["opencv"]
    );
    println!(
        "                      reproj_rms  proj_vs_truth  dist_field  max|dK|  fx fy cx cy err"
    );
    for (name, rms, e) in [
        ("navi (thesis model)", full.camera.reprojection_rms_px, &ef),
        ("navi (OpenCV model)", same.camera.reprojection_rms_px, &es),
    ] {
        println!(
            "{name:<22}{rms:>10.4}{:>15.4}{:>12.4}{:>9.3}  {:.3} {:.3} {:.3} {:.3}",
            e.projection_rms_px,
            e.distortion_field_rms_px,
            k_err(e),
            e.fx_px,
            e.fy_px,
            e.cx_px,
            e.cy_px
        );
    }
    println!(
        "{:<22}{:>10.4}{:>15.4}{:>12.4}{:>9.3}  {:.3} {:.3} {:.3} {:.3}",
        "OpenCV thin prism",
        f(&cv, "reprojection_rms_px"),
        f(&cv, "projection_rms_px"),
        f(&cv, "distortion_field_rms_px"),
        cv_k,
        f(&cv, "fx_px"),
        f(&cv, "fy_px"),
        f(&cv, "cx_px"),
        f(&cv, "cy_px")
    );
    // Same model family as OpenCV's: every number at least as good.
    assert!(
        same.camera.reprojection_rms_px <= f(&cv, "reprojection_rms_px"),
        "reprojection"
    );
    assert!(
        es.projection_rms_px <= f(&cv, "projection_rms_px"),
        "projection vs truth"
    );
    assert!(
        es.distortion_field_rms_px <= f(&cv, "distortion_field_rms_px"),
        "distortion field"
    );
    assert!(k_err(&es) <= cv_k, "K: ours {es:?}, OpenCV {cv}");
    // The thesis's full model: at least as good where the model's extra
    // freedom does not matter (against the truth, through its own poses).
    assert!(
        full.camera.reprojection_rms_px <= f(&cv, "reprojection_rms_px"),
        "reprojection (full)"
    );
    assert!(
        ef.projection_rms_px <= f(&cv, "projection_rms_px"),
        "projection vs truth (full)"
    );
}

#[test]
fn calibration_at_least_as_good_as_opencv() {
    if let Err(why) = opencv_available() {
        assert!(
            std::env::var("NAVI_REQUIRE_OPENCV").as_deref() != Ok("1"),
            "NAVI_REQUIRE_OPENCV=1 but {why}"
        );
        println!("skipped: {why}");
        return;
    }
    let dir = std::env::temp_dir().join(format!("navi-fluoro-opencv-{}", std::process::id()));
    for seed in [21, 22] {
        let _ = std::fs::remove_dir_all(&dir);
        compare(&dir, seed);
    }
    let _ = std::fs::remove_dir_all(&dir);
}
