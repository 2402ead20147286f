//! Peer test against OpenCV (`pip install opencv-python-headless numpy`):
//! on noise-free pixels `cv2.triangulatePoints` and our linear triangulation
//! agree to 1e-6 mm, and `cv2.decomposeProjectionMatrix` gives our K, R, C.
//! Skips with a reason when python3 or cv2 is missing, unless
//! `NAVI_REQUIRE_OPENCV=1` (CI), then it fails.

use nalgebra::{Matrix3, Vector3};
use navi_fluoro::carm::projection_in_world;
use navi_fluoro::dlt::{self, project};
use navi_fluoro::stereo;
use navi_fluoro::trial::Rig;
use std::io::Write;
use std::process::{Command, Stdio};

fn opencv_available() -> Result<(), String> {
    let ok = Command::new("python3")
        .args(["-c", "import cv2, numpy"])
        .output()
        .map(|o| o.status.success());
    match ok {
        Ok(true) => Ok(()),
        Ok(false) => {
            Err("python3 has no cv2/numpy (pip install opencv-python-headless numpy)".into())
        }
        Err(e) => Err(format!("no python3: {e}")),
    }
}

fn skip_or_fail(why: String) {
    if std::env::var("NAVI_REQUIRE_OPENCV").as_deref() == Ok("1") {
        panic!("NAVI_REQUIRE_OPENCV=1 but {why}");
    }
    eprintln!("skipping the OpenCV peer test: {why}");
}

fn rows<const R: usize, const C: usize>(m: &nalgebra::SMatrix<f64, R, C>) -> Vec<Vec<f64>> {
    (0..R)
        .map(|r| (0..C).map(|c| m[(r, c)]).collect())
        .collect()
}

fn mat3(v: &serde_json::Value) -> Matrix3<f64> {
    Matrix3::from_fn(|r, c| v[r][c].as_f64().unwrap())
}

#[test]
fn opencv_agrees_with_linear_triangulation_and_decomposition() {
    if let Err(why) = opencv_available() {
        skip_or_fail(why);
        return;
    }
    let rig = Rig::default();
    let mut cases = Vec::new();
    for baseline in [20.0, 30.0, 40.0] {
        let pa = projection_in_world(&rig.k, &rig.camera_in_world(-baseline / 2.0));
        let pb = projection_in_world(&rig.k, &rig.camera_in_world(baseline / 2.0));
        let pts: Vec<Vector3<f64>> = (0..20)
            .map(|i| {
                let t = f64::from(i);
                Vector3::new(
                    60.0 * (t * 0.7).sin(),
                    80.0 * (t * 1.3).cos(),
                    40.0 * (t * 0.4).sin(),
                )
            })
            .collect();
        cases.push((pa, pb, pts));
    }
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/stereo_opencv.py");
    for (pa, pb, pts) in cases {
        let ua: Vec<[f64; 2]> = pts
            .iter()
            .map(|x| project(&pa, x).unwrap().into())
            .collect();
        let ub: Vec<[f64; 2]> = pts
            .iter()
            .map(|x| project(&pb, x).unwrap().into())
            .collect();
        let input = serde_json::json!({"camera_a": rows(&pa), "camera_b": rows(&pb), "uv_a": ua, "uv_b": ub});
        let mut child = Command::new("python3")
            .arg(script)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("python3");
        child
            .stdin
            .take()
            .unwrap()
            .write_all(input.to_string().as_bytes())
            .unwrap();
        let out = child.wait_with_output().unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        for (i, x) in pts.iter().enumerate() {
            let ours = stereo::triangulate_linear(&pa, &pb, &ua[i].into(), &ub[i].into()).unwrap();
            let theirs = Vector3::new(
                v["points_mm"][i][0].as_f64().unwrap(),
                v["points_mm"][i][1].as_f64().unwrap(),
                v["points_mm"][i][2].as_f64().unwrap(),
            );
            assert!(
                (ours - theirs).norm() < 1e-6,
                "point {i}: ours {ours} opencv {theirs}"
            );
            assert!((ours - x).norm() < 1e-6);
        }
        for (p, d) in [(pa, &v["decompositions"][0]), (pb, &v["decompositions"][1])] {
            let ours = dlt::decompose(&p).unwrap();
            let k = mat3(&d["K"]);
            let r = mat3(&d["R"]);
            let c = Vector3::new(
                d["center"][0].as_f64().unwrap(),
                d["center"][1].as_f64().unwrap(),
                d["center"][2].as_f64().unwrap(),
            );
            assert!(
                (ours.k - k).abs().max() < 1e-6,
                "K ours {} opencv {k}",
                ours.k
            );
            assert!(
                (ours.camera_from_world - r).abs().max() < 1e-9,
                "R ours {} opencv {r}",
                ours.camera_from_world
            );
            assert!(
                (ours.center_mm - c).norm() < 1e-6,
                "C ours {} opencv {c}",
                ours.center_mm
            );
        }
    }
}
