//! `navi register` through the built binary: ordered and unordered
//! registration, the registration file, the predicted TRE, refusals with
//! their reasons, `register patient-frame`, and a foreign peer (numpy SVD and
//! scipy's `Rotation.align_vectors`, tests/python/register_umeyama_peer.py).
//! Without numpy/scipy the peer test prints `skipped: ...`; with
//! NAVI_REQUIRE_SCIPY=1 it fails instead.

use nalgebra::{Isometry3, Matrix4, Vector3};
use navi_register::noise::GaussianRng;
use navi_register::{predicted_tre_mm, Point, RegistrationFile};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const NAVI: &str = env!("CARGO_BIN_EXE_navi");

fn navi(args: &[&str]) -> Output {
    Command::new(NAVI).args(args).output().expect("run navi")
}

fn dir(test: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("navi-register-cli-{}-{test}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn write_points(path: &Path, points: &[Point]) {
    let mut s = String::from("x_mm,y_mm,z_mm\n");
    for p in points {
        s += &format!("{:?},{:?},{:?}\n", p.x, p.y, p.z);
    }
    std::fs::write(path, s).unwrap();
}

fn json_of(out: &Output) -> Value {
    assert!(
        out.status.success(),
        "navi failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(text.trim().lines().count(), 1, "one JSON object: {text}");
    serde_json::from_str(text.trim()).expect("stdout is JSON")
}

fn matrix(v: &Value) -> Matrix4<f64> {
    Matrix4::from_fn(|r, c| v[r][c].as_f64().expect("number"))
}

fn layout() -> Vec<Point> {
    vec![
        Point::new(150.0, -110.0, 0.0),
        Point::new(-150.0, -110.0, 10.0),
        Point::new(0.0, -90.0, -450.0),
        Point::new(40.0, -130.0, -220.0),
        Point::new(-70.0, -60.0, -330.0),
    ]
}

fn rcs_from_ct() -> Isometry3<f64> {
    Isometry3::new(
        Vector3::new(800.0, -200.0, -300.0),
        Vector3::new(1.5, 0.1, -0.2),
    )
}

#[test]
fn ordered_registration_writes_the_file_and_predicts_tre() {
    let d = dir("ordered");
    let ct = layout();
    let rcs: Vec<Point> = ct.iter().map(|p| rcs_from_ct() * p).collect();
    write_points(&d.join("rcs.csv"), &rcs);
    write_points(&d.join("ct.csv"), &ct);
    let out_file = d.join("reg.json");
    let (rcs_csv, ct_csv) = (d.join("rcs.csv"), d.join("ct.csv"));
    let args = [
        "register",
        "--fixed",
        rcs_csv.to_str().unwrap(),
        "--moving",
        ct_csv.to_str().unwrap(),
        "--fle-mm",
        "0.5",
        "--target-mm",
        "30,-20,-200",
        "--out",
        out_file.to_str().unwrap(),
        "--json",
    ];
    let v = json_of(&navi(&args));
    let m = matrix(&v["fixed_from_moving"]);
    assert!((m - rcs_from_ct().to_homogeneous()).abs().max() < 1e-9);
    assert!(v["fre_mm"].as_f64().unwrap() < 1e-9);
    assert_eq!(
        v["pairs"],
        serde_json::json!([[0, 0], [1, 1], [2, 2], [3, 3], [4, 4]])
    );
    assert_eq!(v["fre_per_marker_mm"].as_array().unwrap().len(), 5);
    assert_eq!(v["fixed_frame"], "RCS");
    assert_eq!(v["moving_frame"], "CT_LPS");
    let target = Point::new(30.0, -20.0, -200.0);
    let tre = predicted_tre_mm(&ct, &target, 0.5).unwrap();
    assert!((v["predicted_tre_mm"].as_f64().unwrap() - tre).abs() < 1e-12);
    let t_rcs = rcs_from_ct() * target;
    let got: Vec<f64> = v["target_fixed_mm"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    assert!((Vector3::new(got[0], got[1], got[2]) - t_rcs.coords).norm() < 1e-9);
    assert!((v["expected_fre_mm"].as_f64().unwrap() - 0.5 * (0.6f64).sqrt()).abs() < 1e-12);
    // The file holds the same transform; `navi ct plan` reads it back.
    let file = RegistrationFile::read(&out_file).unwrap();
    assert!(
        (file.fixed_from_moving().unwrap().to_homogeneous() - m)
            .abs()
            .max()
            < 1e-12
    );
    assert_eq!(file.fle_mm, Some(0.5));
    // The text form works too.
    let text = navi(&args[..args.len() - 1]);
    assert!(text.status.success());
    assert!(String::from_utf8_lossy(&text.stdout).contains("FRE"));
}

#[test]
fn unordered_registration_finds_pairs_and_ignores_a_stray_point() {
    let d = dir("unordered");
    let ct = layout();
    let mut rng = GaussianRng::new(4);
    let order = [3usize, 0, 4, 1, 2];
    let mut rcs: Vec<Point> = order
        .iter()
        .map(|&j| rcs_from_ct() * ct[j] + rng.normal3(0.2))
        .collect();
    rcs.insert(2, Point::new(0.0, 0.0, 0.0));
    write_points(&d.join("rcs.csv"), &rcs);
    write_points(&d.join("ct.csv"), &ct);
    let v = json_of(&navi(&[
        "--json",
        "register",
        "--unordered",
        "--fixed",
        d.join("rcs.csv").to_str().unwrap(),
        "--moving",
        d.join("ct.csv").to_str().unwrap(),
    ]));
    assert_eq!(
        v["pairs"],
        serde_json::json!([[0, 3], [1, 0], [3, 4], [4, 1], [5, 2]])
    );
    assert_eq!(v["unmatched_fixed"], serde_json::json!([2]));
    let fre = v["fre_mm"].as_f64().unwrap();
    assert!(fre > 0.0 && fre < 1.0, "{fre}");
    // Ordered, the same files are refused: the counts differ.
    let out = navi(&[
        "register",
        "--fixed",
        d.join("rcs.csv").to_str().unwrap(),
        "--moving",
        d.join("ct.csv").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--unordered"));
}

#[test]
fn refusals_say_why_and_write_nothing() {
    let d = dir("refuse");
    let ct = layout();
    write_points(&d.join("ct.csv"), &ct);
    let ct_csv = d.join("ct.csv");
    let out_file = d.join("reg.json");
    let cases: Vec<(&str, String, &str)> = vec![
        ("header.csv", "x,y,z\n1,2,3\n".into(), "line 1"),
        ("row.csv", "x_mm,y_mm,z_mm\n1,2,3\n4,5\n".into(), "line 3"),
        (
            "nan.csv",
            "x_mm,y_mm,z_mm\n1,2,3\n4,NaN,6\n".into(),
            "line 3",
        ),
        (
            "line.csv",
            "x_mm,y_mm,z_mm\n0,0,0\n100,0,0\n200,0.5,0\n300,0,0\n400,0,0\n".into(),
            "collinear",
        ),
        (
            "two.csv",
            "x_mm,y_mm,z_mm\n0,0,0\n100,0,0\n".into(),
            "at least 3",
        ),
    ];
    for (name, text, needle) in cases {
        let p = d.join(name);
        std::fs::write(&p, text).unwrap();
        // Two points against five would be refused for the count first.
        let movings = if name == "two.csv" {
            vec![&p]
        } else {
            vec![&p, &ct_csv]
        };
        for moving in movings {
            let out = navi(&[
                "register",
                "--fixed",
                p.to_str().unwrap(),
                "--moving",
                moving.to_str().unwrap(),
                "--out",
                out_file.to_str().unwrap(),
            ]);
            let err = String::from_utf8_lossy(&out.stderr);
            assert!(!out.status.success(), "{name} accepted");
            assert!(
                err.contains(needle),
                "{name}: `{err}` should contain `{needle}`"
            );
            assert!(
                !out_file.exists(),
                "{name}: a refused registration wrote a file"
            );
        }
    }
    // A near-symmetric layout is ambiguous when unordered.
    let iso = [
        Point::new(-100.0, 0.0, 0.0),
        Point::new(100.5, 0.0, 0.0),
        Point::new(0.0, 300.0, 0.0),
    ];
    write_points(&d.join("iso_ct.csv"), &iso);
    write_points(&d.join("iso_rcs.csv"), &iso.map(|p| rcs_from_ct() * p));
    let out = navi(&[
        "register",
        "--unordered",
        "--fixed",
        d.join("iso_rcs.csv").to_str().unwrap(),
        "--moving",
        d.join("iso_ct.csv").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("symmetric"));
}

#[test]
fn patient_frame_command() {
    let d = dir("patient");
    let p = d.join("markers.csv");
    std::fs::write(&p, "x_mm,y_mm,z_mm\n150,0,0\n-150,0,0\n0,-450,0\n").unwrap();
    let v = json_of(&navi(&[
        "register",
        "patient-frame",
        "--markers",
        p.to_str().unwrap(),
        "--pelvis",
        "2",
        "--json",
    ]));
    assert_eq!(v["origin_mm"], serde_json::json!([0.0, -150.0, 0.0]));
    assert_eq!(v["y_axis"], serde_json::json!([0.0, -1.0, 0.0]));
    assert_eq!(v["z_axis"], serde_json::json!([0.0, 0.0, 1.0]));
    let bad = navi(&[
        "register",
        "patient-frame",
        "--markers",
        p.to_str().unwrap(),
        "--pelvis",
        "3",
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("pelvis"));
}

fn python() -> String {
    std::env::var("NAVI_PYTHON").unwrap_or_else(|_| "python3".into())
}

#[test]
fn numpy_and_scipy_agree_with_navi_on_noisy_data() {
    let required = std::env::var("NAVI_REQUIRE_SCIPY").as_deref() == Ok("1");
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/python/register_umeyama_peer.py");
    let d = dir("peer");
    let mut rng = GaussianRng::new(17);
    for case in 0..5 {
        let truth = Isometry3::new(rng.normal3(300.0), rng.normal3(1.2));
        let n = if case == 0 { 5 } else { 3 + case };
        let ct: Vec<Point> = (0..n).map(|_| Point::from(rng.normal3(120.0))).collect();
        // 1 mm noise and, in case 0, a mirrored 3D set (no rotation fits it):
        // the reflection guards must agree.
        let rcs: Vec<Point> = ct
            .iter()
            .map(|p| {
                let q = if case == 0 {
                    Point::new(-p.x, p.y, p.z)
                } else {
                    *p
                };
                truth * q + rng.normal3(1.0)
            })
            .collect();
        let (f, m) = (
            d.join(format!("f{case}.csv")),
            d.join(format!("m{case}.csv")),
        );
        write_points(&f, &rcs);
        write_points(&m, &ct);
        let v = json_of(&navi(&[
            "register",
            "--json",
            "--fixed",
            f.to_str().unwrap(),
            "--moving",
            m.to_str().unwrap(),
        ]));
        let ours = matrix(&v["fixed_from_moving"]);
        let peer = Command::new(python()).arg(&script).arg(&f).arg(&m).output();
        let Ok(peer) = peer else {
            assert!(
                !required,
                "NAVI_REQUIRE_SCIPY=1 but {} does not run",
                python()
            );
            println!(
                "skipped: {} not found (NAVI_REQUIRE_SCIPY=1 makes this fail)",
                python()
            );
            return;
        };
        assert!(
            peer.status.success(),
            "peer failed: {}",
            String::from_utf8_lossy(&peer.stderr)
        );
        let p: Value = serde_json::from_str(String::from_utf8_lossy(&peer.stdout).trim()).unwrap();
        let missing = p["missing"].as_array().unwrap();
        if !missing.is_empty() {
            assert!(
                !required,
                "NAVI_REQUIRE_SCIPY=1 but python lacks {missing:?}: pip install numpy scipy"
            );
            println!("skipped: python lacks {missing:?} (pip install numpy scipy; NAVI_REQUIRE_SCIPY=1 makes this fail)");
        }
        for key in ["numpy", "scipy"] {
            if p[key].is_null() {
                continue;
            }
            let diff = (matrix(&p[key]) - ours).abs().max();
            assert!(diff < 1e-8, "case {case}: {key} differs by {diff}");
            println!("case {case} ({n} points): {key} agrees within {diff:.1e}");
        }
    }
}
