//! OpenCV as the peer (tests/python/handeye_opencv.py): the closed forms
//! equal OpenCV's on noise-free data (separable = SHAH, simultaneous = LI,
//! Park-Martin = PARK; every OpenCV method equals the truth), and with
//! tracker noise (0.25 mm, 0.1 deg) and 30 poses the refined method has at
//! most half the error of OpenCV's best robot-world method (SHAH or LI) in
//! rotation and translation of both unknowns, averaged over 20 seeds.
//! Without `python3 -c 'import cv2, numpy'` it skips with a reason; with
//! NAVI_REQUIRE_OPENCV=1 it fails instead.

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};
use navi_handeye::data::poses_to_csv;
use navi_handeye::metrics::truth_error;
use navi_handeye::sim::Scenario;
use navi_handeye::{calibrate, Calibration, Method, NoiseModel, PosePair};
use serde_json::Value;
use std::path::PathBuf;
use std::process::Command;

fn python() -> String {
    std::env::var("NAVI_PYTHON").unwrap_or_else(|_| "python3".into())
}

fn script() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/python/handeye_opencv.py")
}

fn opencv_available() -> bool {
    let ok = Command::new(python())
        .args(["-c", "import cv2, numpy; cv2.calibrateRobotWorldHandEye"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if !ok {
        assert!(
            std::env::var("NAVI_REQUIRE_OPENCV").as_deref() != Ok("1"),
            "NAVI_REQUIRE_OPENCV=1 but `{} -c 'import cv2, numpy'` fails: pip install opencv-python-headless numpy",
            python()
        );
        println!("skipped: OpenCV missing (pip install opencv-python-headless numpy; NAVI_REQUIRE_OPENCV=1 makes this fail)");
    }
    ok
}

fn run_opencv(poses: &[PosePair], tag: &str) -> Value {
    let dir = std::env::temp_dir().join(format!("navi-handeye-cv-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let csv = dir.join(format!("{tag}.csv"));
    std::fs::write(&csv, poses_to_csv(poses)).unwrap();
    let out = Command::new(python())
        .arg(script())
        .arg(&csv)
        .output()
        .expect("python runs");
    let _ = std::fs::remove_file(&csv);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("one JSON object")
}

fn pose_of(v: &Value) -> Option<Isometry3<f64>> {
    let rows = v.as_array()?;
    let mut m = Matrix4::zeros();
    for (i, r) in rows.iter().enumerate() {
        for (j, x) in r.as_array()?.iter().enumerate() {
            m[(i, j)] = x.as_f64()?;
        }
    }
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    Some(Isometry3::from_parts(
        Translation3::from(Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)])),
        UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r)),
    ))
}

/// Largest difference of rotation entries and of translations (mm).
fn diff(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    let ra = a.rotation.to_rotation_matrix().into_inner();
    let rb = b.rotation.to_rotation_matrix().into_inner();
    (
        (ra - rb).amax(),
        (a.translation.vector - b.translation.vector).amax(),
    )
}

#[test]
fn closed_forms_equal_opencv_on_noise_free_data() {
    if !opencv_available() {
        return;
    }
    let s = Scenario::thesis_like();
    let mut worst = (0.0f64, 0.0f64);
    for seed in 1..=4 {
        let (_, exact) = s.draw(30, seed);
        let cv = run_opencv(&exact, &format!("exact{seed}"));
        for (ours, theirs) in [
            (Method::Separable, "SHAH"),
            (Method::Simultaneous, "LI"),
            (Method::ParkMartin, "PARK"),
        ] {
            let c = calibrate(&exact, ours, &NoiseModel::default())
                .unwrap()
                .calibration;
            let tool = pose_of(&cv[theirs]["tool_in_ee"]).unwrap();
            let (r, t) = diff(&c.tool_in_ee, &tool);
            worst = (worst.0.max(r), worst.1.max(t));
            assert!(
                r < 1e-9 && t < 1e-9,
                "{ours:?} vs {theirs}, seed {seed}: rot {r:e}, trans {t:e} mm"
            );
            if let Some(base) = pose_of(&cv[theirs]["base_in_ref"]) {
                let (r, t) = diff(&c.base_in_ref, &base);
                worst = (worst.0.max(r), worst.1.max(t));
                assert!(
                    r < 1e-9 && t < 1e-9,
                    "{ours:?} vs {theirs} base_in_ref, seed {seed}: rot {r:e}, trans {t:e} mm"
                );
            }
        }
        for theirs in ["TSAI", "HORAUD", "ANDREFF", "DANIILIDIS"] {
            let tool = pose_of(&cv[theirs]["tool_in_ee"]).unwrap();
            let (r, t) = diff(&s.truth.tool_in_ee, &tool);
            assert!(
                r < 1e-6 && t < 1e-6,
                "{theirs} seed {seed}: rot {r:e}, trans {t:e}"
            );
        }
    }
    println!(
        "noise-free, 30 poses, 4 seeds: largest difference to OpenCV {:.1e} (rotation entries), {:.1e} mm",
        worst.0, worst.1
    );
}

#[derive(Default, Clone, Copy)]
struct Acc([f64; 4]);

impl Acc {
    fn add(&mut self, est: &Calibration, truth: &Calibration, n: f64) {
        let e = truth_error(est, truth);
        self.0[0] += e.base_in_ref_rot_deg / n;
        self.0[1] += e.base_in_ref_trans_mm / n;
        self.0[2] += e.tool_in_ee_rot_deg / n;
        self.0[3] += e.tool_in_ee_trans_mm / n;
    }
}

#[test]
fn refined_has_at_most_half_of_opencvs_best_error() {
    if !opencv_available() {
        return;
    }
    let s = Scenario::thesis_like();
    let seeds = 20u64;
    let n = seeds as f64;
    let mut rows: Vec<(&str, Acc, bool)> = Vec::new();
    let mut acc = std::collections::BTreeMap::<&str, (Acc, bool)>::new();
    for seed in 1..=seeds {
        let (noisy, _) = s.draw(30, 1000 + seed);
        let cv = run_opencv(&noisy, &format!("noisy{seed}"));
        for m in [
            "SHAH",
            "LI",
            "TSAI",
            "PARK",
            "HORAUD",
            "ANDREFF",
            "DANIILIDIS",
        ] {
            let tool = pose_of(&cv[m]["tool_in_ee"]).unwrap();
            let base = pose_of(&cv[m]["base_in_ref"]);
            let has_base = base.is_some();
            // Hand-eye methods estimate tool_in_ee only; base_in_ref as the
            // navi Park-Martin path derives it (mean over the poses).
            let base = base.unwrap_or_else(|| {
                navi_handeye::closed_form::base_in_ref_given_tool(&noisy, &tool).unwrap()
            });
            let e = acc.entry(m).or_insert((Acc::default(), has_base));
            e.0.add(
                &Calibration {
                    base_in_ref: base,
                    tool_in_ee: tool,
                },
                &s.truth,
                n,
            );
        }
        for m in [
            Method::Separable,
            Method::Simultaneous,
            Method::ParkMartin,
            Method::Refined,
        ] {
            let c = calibrate(&noisy, m, &s.noise).unwrap().calibration;
            acc.entry(m.name())
                .or_insert((Acc::default(), true))
                .0
                .add(&c, &s.truth, n);
        }
    }
    println!(
        "30 poses, tracker 0.25 mm / 0.1 deg, robot 0.05 mm / 0.01 deg, mean of {seeds} seeds:"
    );
    println!(
        "| method | base_in_ref rot deg | base_in_ref mm | tool_in_ee rot deg | tool_in_ee mm |"
    );
    println!("|---|---|---|---|---|");
    for (k, (a, has_base)) in &acc {
        rows.push((k, *a, *has_base));
        println!(
            "| {k}{} | {:.4} | {:.3} | {:.4} | {:.3} |",
            if *has_base { "" } else { " (base by mean)" },
            a.0[0],
            a.0[1],
            a.0[2],
            a.0[3]
        );
    }
    let refined = acc["refined"].0;
    for k in 0..4 {
        let best = acc["SHAH"].0 .0[k].min(acc["LI"].0 .0[k]);
        assert!(
            refined.0[k] <= 0.5 * best,
            "component {k}: refined {} vs OpenCV's best {best}",
            refined.0[k]
        );
    }
}
