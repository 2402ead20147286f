//! `navi fluoro triangulate | epiline` on camera files and `navi
//! trial fluoro` end to end on the in-process emulated arm.

use nalgebra::{Vector3, Vector4};
use navi_fluoro::carm::projection_in_world;
use navi_fluoro::dlt::project;
use navi_fluoro::trial::Rig;
use std::path::PathBuf;
use std::process::Command;

fn navi(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_navi"))
        .args(args)
        .output()
        .expect("run navi")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("navi-fluoro-stereo-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

/// Writes a camera file for the rig's camera at orbit angle `angle_deg`.
fn camera_file(name: &str, angle_deg: f64) -> (PathBuf, nalgebra::Matrix3x4<f64>) {
    let rig = Rig::default();
    let camera_in_world = rig.camera_in_world(angle_deg);
    let cfw = camera_in_world.inverse().to_homogeneous();
    let rows = |m: &nalgebra::Matrix4<f64>| -> Vec<Vec<f64>> {
        (0..4)
            .map(|r| (0..4).map(|c| m[(r, c)]).collect())
            .collect()
    };
    let k: Vec<Vec<f64>> = (0..3)
        .map(|r| (0..3).map(|c| rig.k[(r, c)]).collect())
        .collect();
    let v = serde_json::json!({
        "image_size": rig.image_size,
        "K": k,
        "distortion": {"radial": [0.0, 0.0, 0.0], "tangential": [0.0, 0.0, 0.0, 0.0], "prism": [0.0, 0.0]},
        "reprojection_rms_px": 0.0,
        "camera_from_world": rows(&cfw),
    });
    let path = tmp(name);
    std::fs::write(&path, v.to_string()).unwrap();
    (path, projection_in_world(&rig.k, &camera_in_world))
}

fn json_of(out: &std::process::Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("JSON on stdout")
}

#[test]
fn triangulate_and_epiline_on_camera_files() {
    let (a, pa) = camera_file("a.json", -15.0);
    let (b, pb) = camera_file("b.json", 15.0);
    let x = Vector3::new(12.5, -30.0, 20.0);
    let (ua, ub) = (project(&pa, &x).unwrap(), project(&pb, &x).unwrap());
    let (sa, sb) = (format!("{},{}", ua.x, ua.y), format!("{},{}", ub.x, ub.y));
    let v = json_of(&navi(&[
        "--json",
        "fluoro",
        "triangulate",
        "--camera-a",
        a.to_str().unwrap(),
        "--camera-b",
        b.to_str().unwrap(),
        "--uv-a",
        &sa,
        "--uv-b",
        &sb,
    ]));
    let p: Vec<f64> = v["point_mm"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_f64().unwrap())
        .collect();
    assert!((Vector3::new(p[0], p[1], p[2]) - x).norm() < 1e-6, "{v}");
    let e: Vec<f64> = v["reprojection_px"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_f64().unwrap())
        .collect();
    assert_eq!(e.len(), 2);
    assert!(e.iter().all(|e| *e < 1e-6), "{v}");

    let v = json_of(&navi(&[
        "--json",
        "fluoro",
        "epiline",
        "--camera-a",
        a.to_str().unwrap(),
        "--camera-b",
        b.to_str().unwrap(),
        "--uv-a",
        &sa,
    ]));
    let l: Vec<f64> = v["line"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_f64().unwrap())
        .collect();
    assert!((l[0] * ub.x + l[1] * ub.y + l[2]).abs() < 1e-6, "{v}");
    assert_eq!(v["image_crossing_px"].as_array().unwrap().len(), 2, "{v}");

    // Same view twice: refused with the reason.
    let out = navi(&[
        "fluoro",
        "triangulate",
        "--camera-a",
        a.to_str().unwrap(),
        "--camera-b",
        a.to_str().unwrap(),
        "--uv-a",
        &sa,
        "--uv-b",
        &sa,
    ]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("same place"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // A camera file without a pose.
    let bad = tmp("nopose.json");
    std::fs::write(
        &bad,
        r#"{"image_size": [1280, 960], "K": [[1000,0,640],[0,1000,480],[0,0,1]],
            "distortion": {"radial": [0,0,0], "tangential": [0,0,0,0], "prism": [0,0]},
            "reprojection_rms_px": 0.1}"#,
    )
    .unwrap();
    let out = navi(&[
        "fluoro",
        "epiline",
        "--camera-a",
        bad.to_str().unwrap(),
        "--camera-b",
        b.to_str().unwrap(),
        "--uv-a",
        "1,2",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("camera_from_world"));
    let _ = Vector4::<f64>::zeros();
}

#[test]
fn trial_fluoro_runs_end_to_end_on_the_emulated_arm() {
    let v = json_of(&navi(&[
        "trial",
        "fluoro",
        "--baseline-deg",
        "40",
        "--sphere-mm",
        "10",
        "--trials",
        "3",
        "--seed",
        "5",
        "--json",
    ]));
    assert_eq!(v["trials"], 3, "{v}");
    let hits = v["hits"].as_u64().unwrap();
    let e = &v["error_mm"];
    let (mean, rms, max) = (
        e["mean"].as_f64().unwrap(),
        e["rms"].as_f64().unwrap(),
        e["max"].as_f64().unwrap(),
    );
    assert!(
        mean > 0.0 && mean <= rms + 1e-12 && rms <= max + 1e-12,
        "{v}"
    );
    // 10 mm spheres: the thesis's 100 %.
    assert_eq!(hits, 3, "{v}");
    // The arm really moved: each reached entry within a fraction of a mm of the plan.
    for t in v["per_trial"].as_array().unwrap() {
        assert!(t["entry_reached_error_mm"].as_f64().unwrap() < 0.5, "{t}");
    }
    // Noise-free (except the arm itself): the tip lands on the target.
    let v = json_of(&navi(&[
        "trial",
        "fluoro",
        "--trials",
        "2",
        "--seed",
        "5",
        "--json",
        "--localizer-std-mm",
        "0",
        "--pixel-std-px",
        "0",
        "--board-pixel-std-px",
        "0",
        "--robot-std-mm",
        "0",
    ]));
    assert!(v["error_mm"]["max"].as_f64().unwrap() < 0.5, "{v}");
    assert!(
        v["sphere_distance_error_mm"]["max"].as_f64().unwrap() < 1e-6,
        "{v}"
    );
    // The budget replays the same trials with an ideal robot: with the
    // robot noise off, its "all" line is the arm run's target estimates.
    let v = json_of(&navi(&[
        "trial",
        "fluoro",
        "--trials",
        "3",
        "--seed",
        "6",
        "--json",
        "--robot-std-mm",
        "0",
        "--budget",
    ]));
    let est_max = v["per_trial"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t["target_estimate_error_mm"].as_f64().unwrap())
        .fold(0.0, f64::max);
    let all = v["budget"]
        .as_array()
        .unwrap()
        .iter()
        .find(|l| l["source"] == "all")
        .expect("all line");
    assert!(
        (all["error_mm"]["max"].as_f64().unwrap() - est_max).abs() < 1e-9,
        "{v}"
    );
    let sources: Vec<&str> = v["budget"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l["source"].as_str().unwrap())
        .collect();
    assert_eq!(
        sources,
        [
            "localizer",
            "carm_calibration",
            "triangulation",
            "robot",
            "all"
        ]
    );
    assert!(v["arm_error_mm"]["max"].as_f64().unwrap() < 1.0, "{v}");
    // Refused parameters change nothing and say which.
    let out = navi(&["trial", "fluoro", "--baseline-deg", "0"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("baseline_deg"));
}

#[test]
fn dlt_writes_a_camera_file_that_triangulates() {
    let rig = Rig::default();
    let (b, pb) = camera_file("dlt-b.json", 15.0);
    let pa = projection_in_world(&rig.k, &rig.camera_in_world(-15.0));
    let mut pts = Vec::new();
    for i in 0..3 {
        for j in 0..3 {
            for l in 0..2 {
                pts.push(Vector3::new(
                    80.0 * f64::from(i) - 80.0,
                    80.0 * f64::from(j) - 80.0,
                    70.0 * f64::from(l) - 35.0 + 5.0 * f64::from(i),
                ));
            }
        }
    }
    let px: Vec<[f64; 2]> = pts
        .iter()
        .map(|x| project(&pa, x).unwrap().into())
        .collect();
    let pts_json: Vec<[f64; 3]> = pts.iter().map(|p| [p.x, p.y, p.z]).collect();
    let input = tmp("dlt-in.json");
    std::fs::write(
        &input,
        serde_json::json!({"points_mm": pts_json, "pixels": px, "image_size": [1290, 960]})
            .to_string(),
    )
    .unwrap();
    let cam = tmp("dlt-a.json");
    let v = json_of(&navi(&[
        "--json",
        "fluoro",
        "dlt",
        "--points",
        input.to_str().unwrap(),
        "--out",
        cam.to_str().unwrap(),
    ]));
    assert!(v["reprojection_rms_px"].as_f64().unwrap() < 1e-6, "{v}");
    let k = &v["K"];
    assert!(
        (k[0][0].as_f64().unwrap() - rig.k[(0, 0)]).abs() < 1e-6,
        "{v}"
    );
    let x = Vector3::new(5.0, 10.0, -20.0);
    let (ua, ub) = (project(&pa, &x).unwrap(), project(&pb, &x).unwrap());
    let v = json_of(&navi(&[
        "--json",
        "fluoro",
        "triangulate",
        "--camera-a",
        cam.to_str().unwrap(),
        "--camera-b",
        b.to_str().unwrap(),
        "--uv-a",
        &format!("{},{}", ua.x, ua.y),
        "--uv-b",
        &format!("{},{}", ub.x, ub.y),
    ]));
    let p: Vec<f64> = v["point_mm"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_f64().unwrap())
        .collect();
    assert!((Vector3::new(p[0], p[1], p[2]) - x).norm() < 1e-6, "{v}");
    // A planar object is refused with the reason, and no file is written.
    let flat: Vec<[f64; 3]> = pts.iter().map(|p| [p.x, p.y, 0.0]).collect();
    std::fs::write(
        &input,
        serde_json::json!({"points_mm": flat, "pixels": px}).to_string(),
    )
    .unwrap();
    let out = tmp("dlt-flat.json");
    let r = navi(&[
        "fluoro",
        "dlt",
        "--points",
        input.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!r.status.success());
    assert!(
        String::from_utf8_lossy(&r.stderr).contains("coplanar"),
        "{}",
        String::from_utf8_lossy(&r.stderr)
    );
    assert!(!out.exists());
    std::fs::write(
        &input,
        serde_json::json!({"points_mm": &pts_json[..5], "pixels": &px[..5]}).to_string(),
    )
    .unwrap();
    let r = navi(&["fluoro", "dlt", "--points", input.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&r.stderr).contains("at least 6"));
}
