//! The navi-us tracker against OpenCV's HoughCircles (HOUGH_GRADIENT) on
//! the same rendered frames: the peer is
//! host/ultrasound/tests/python/opencv_hough.py (its parameters are
//! documented there). Goal of issue 15: centre error (mean and max against
//! the truth) no worse than OpenCV's, and the Kalman output steadier than
//! the raw detections; both are printed. Outside CI a missing OpenCV skips
//! with `skipped: opencv missing`; with NAVI_REQUIRE_OPENCV=1 it fails.

use navi_us::render::Truth;
use navi_us::sequence::{error_stats, jitter_px, ErrorStats};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

const NAVI: &str = env!("CARGO_BIN_EXE_navi");
type Track = Vec<Option<[f64; 2]>>;

fn python() -> String {
    std::env::var("NAVI_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn opencv_available() -> bool {
    Command::new(python())
        .args(["-c", "import cv2, numpy"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

fn point(v: &serde_json::Value) -> Option<[f64; 2]> {
    let a = v.as_array()?;
    Some([a[0].as_f64()?, a[1].as_f64()?])
}

/// Frames where both tracks have a value, others `None` (same frames for a
/// fair jitter), and the difference to truth (so the motion's own
/// curvature is not counted as jitter).
fn common(a: &Track, b: &Track) -> Track {
    a.iter().zip(b).map(|(x, y)| y.and(*x)).collect()
}
fn minus(a: &Track, truth: &Track) -> Track {
    a.iter()
        .zip(truth)
        .map(|(x, t)| {
            let (x, t) = (x.as_ref()?, t.as_ref()?);
            Some([x[0] - t[0], x[1] - t[1]])
        })
        .collect()
}

struct Row {
    name: &'static str,
    err: ErrorStats,
    jitter_err: f64,
    jitter: f64,
}

#[test]
fn tracker_is_no_worse_than_opencv_hough_circles_and_kalman_is_steadier() {
    if !opencv_available() {
        assert!(
            std::env::var("NAVI_REQUIRE_OPENCV").as_deref() != Ok("1"),
            "NAVI_REQUIRE_OPENCV=1 but `{} -c 'import cv2, numpy'` fails: pip install opencv-python-headless numpy",
            python()
        );
        println!("skipped: opencv missing (pip install opencv-python-headless numpy; NAVI_REQUIRE_OPENCV=1 makes this fail)");
        return;
    }
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("ultrasound/tests/python/opencv_hough.py");
    let mut rows_all: Vec<(String, Vec<Row>)> = Vec::new();
    for (seed, size) in [(11u64, "256x256"), (12, "256x256"), (13, "360x600")] {
        let dir: PathBuf =
            std::env::temp_dir().join(format!("navi-us-{}-opencv-{seed}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let out = Command::new(NAVI)
            .args(["us", "render", "--frames", "40", "--size", size, "--seed"])
            .arg(seed.to_string())
            .arg("--out")
            .arg(&dir)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let truth: Truth =
            serde_json::from_slice(&std::fs::read(dir.join("truth.json")).unwrap()).unwrap();
        let (r1, r2) = (
            0.875 * truth.params.radius_mm,
            1.125 * truth.params.radius_mm,
        );
        let out = Command::new(NAVI)
            .args(["us", "track", "--json", "--pixel-mm"])
            .arg(truth.params.pixel_mm.to_string())
            .arg("--radius-mm")
            .arg(format!("{r1},{r2}"))
            .arg("--images")
            .arg(&dir)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let lines: Vec<serde_json::Value> = String::from_utf8(out.stdout)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let raw: Track = lines.iter().map(|l| point(&l["center_px"])).collect();
        let filt: Track = lines
            .iter()
            .map(|l| point(&l["filtered_center_px"]))
            .collect();
        let out = Command::new(python())
            .arg(&script)
            .arg("--images")
            .arg(&dir)
            .arg("--radius-px")
            .arg(format!(
                "{},{}",
                r1 / truth.params.pixel_mm,
                r2 / truth.params.pixel_mm
            ))
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "opencv peer failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        let cv: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let cv_track: Track = cv["frames"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| point(&f["center_px"]))
            .collect();
        let gt: Track = truth
            .frames
            .iter()
            .map(|f| (!f.dropout).then_some(f.center_px))
            .collect();
        // Only visible frames count (a detection on a dropout frame is
        // scored nowhere; neither tracker reports one there).
        let visible = |t: &Track| -> Track { t.iter().zip(&gt).map(|(x, g)| g.and(*x)).collect() };
        let (raw, filt, cv_track) = (visible(&raw), visible(&filt), visible(&cv_track));
        let row = |name, t: &Track, other: &Track| Row {
            name,
            err: error_stats(t, &gt),
            jitter_err: jitter_px(&minus(&common(t, other), &gt)),
            jitter: jitter_px(&common(t, other)),
        };
        let rows = vec![
            row("navi raw", &raw, &filt),
            row("navi Kalman", &filt, &raw),
            row("OpenCV", &cv_track, &cv_track),
        ];
        println!(
            "seed {seed} {size}, opencv {} {}",
            cv["opencv"], cv["params"]
        );
        rows_all.push((format!("seed {seed} {size}"), rows));
        std::fs::remove_dir_all(&dir).unwrap();
    }
    println!("| sequence | tracker | frames found | mean err px | max err px | jitter of error px | jitter of track px |");
    println!("|---|---|---|---|---|---|---|");
    for (seq, rows) in &rows_all {
        for r in rows {
            println!(
                "| {seq} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} |",
                r.name, r.err.n, r.err.mean_px, r.err.max_px, r.jitter_err, r.jitter
            );
        }
    }
    for (seq, rows) in &rows_all {
        let (raw, kal, cv) = (&rows[0], &rows[1], &rows[2]);
        assert!(
            raw.err.mean_px <= cv.err.mean_px,
            "{seq}: mean error {} > OpenCV {}",
            raw.err.mean_px,
            cv.err.mean_px
        );
        assert!(
            raw.err.max_px <= cv.err.max_px,
            "{seq}: max error {} > OpenCV {}",
            raw.err.max_px,
            cv.err.max_px
        );
        assert!(
            raw.err.n + 3 >= cv.err.n,
            "{seq}: {} found vs OpenCV {}",
            raw.err.n,
            cv.err.n
        );
        assert!(
            kal.jitter_err < raw.jitter_err,
            "{seq}: Kalman jitter {} not below raw {}",
            kal.jitter_err,
            raw.jitter_err
        );
    }
}
