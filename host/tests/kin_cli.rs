//! The kinematics subcommands through the built `navi` binary.

// The spec prints its reference values to 4 decimals (0.7071 is 1/sqrt 2 rounded).
#![allow(clippy::approx_constant)]

use navi::kinematics::dataset::{generate, to_csv, DatasetSpec};
use navi::kinematics::{JointLimits, JointVector, NaviModel};
use serde_json::Value;
use std::path::PathBuf;
use std::process::{Command, Output};

fn navi(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_navi"))
        .args(args)
        .output()
        .expect("run the navi binary")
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

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("navi-kin-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap()
}

#[test]
fn fk_json_matches_the_spec_reference_with_both_negative_value_forms() {
    for args in [
        vec!["fk", "--q-rad", "-0.5,0,0,0,0,0", "--json"],
        vec!["--json", "fk", "--q-rad=-0.5,0,0,0,0,0"],
    ] {
        let v = json_of(&navi(&args));
        let p = v["position_mm"].as_array().unwrap();
        assert!((f(&p[0]) - 1760.5305).abs() < 1e-3);
        assert!(f(&p[1]).abs() < 1e-3);
        assert!((f(&p[2]) + 121.2677).abs() < 1e-3);
        let r = v["rotation"].as_array().unwrap();
        assert_eq!(r.len(), 3);
        assert!((f(&r[0][0]) - 0.7071).abs() < 1e-4);
        assert!((f(&r[1][1]) - 1.0).abs() < 1e-4);
    }
}

#[test]
fn fk_uses_the_params_file() {
    let path = tmp("params.json");
    let mut dk = vec![0.0; 36];
    dk[1] = 2.5; // dk2: base height +2.5 mm
    std::fs::write(&path, serde_json::json!({ "dk": dk }).to_string()).unwrap();
    let v = json_of(&navi(&[
        "fk",
        "--q-rad",
        "0,0,0,0,0,0",
        "--json",
        "--params",
        path.to_str().unwrap(),
    ]));
    assert!((f(&v["position_mm"][2]) - (70.5025 + 2.5)).abs() < 1e-3);
    // A malformed file is refused with a reason.
    std::fs::write(&path, r#"{"dk": [1, 2]}"#).unwrap();
    let out = navi(&[
        "fk",
        "--q-rad",
        "0,0,0,0,0,0",
        "--params",
        path.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("expected 36"));
}

#[test]
fn ik_json_lists_solutions_that_reach_the_pose() {
    let q = JointVector([0.3, 0.8, -1.1, 0.4, 1.3, -0.6]);
    let t = NaviModel::nominal().tool_in_base(&q).unwrap();
    let pos = format!(
        "{},{},{}",
        t.translation_mm.x, t.translation_mm.y, t.translation_mm.z
    );
    let r: Vec<String> = (0..9)
        .map(|i| format!("{}", t.rotation[(i / 3, i % 3)]))
        .collect();
    let v = json_of(&navi(&[
        "ik",
        "--position-mm",
        &pos,
        "--rotation",
        &r.join(","),
        "--json",
    ]));
    let sols = v["solutions"].as_array().unwrap();
    assert_eq!(sols.len(), 4);
    let mut found = false;
    for s in sols {
        assert!(f(&s["position_error_mm"]) < 1e-3);
        assert!(f(&s["rotation_error_deg"]) < 1e-4);
        let qs: Vec<f64> = s["q_rad"].as_array().unwrap().iter().map(f).collect();
        found |= qs.iter().zip(q.0).all(|(a, b)| (a - b).abs() < 1e-6);
    }
    assert!(found);
}

#[test]
fn ik_refuses_unreachable_poses_and_non_rotations() {
    let out = navi(&[
        "ik",
        "--position-mm",
        "5000,0,0",
        "--rotation",
        "1,0,0,0,1,0,0,0,1",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unreachable"));
    let out = navi(&[
        "ik",
        "--position-mm",
        "1500,0,0",
        "--rotation",
        "1,0,0,0,2,0,0,0,1",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a rotation"));
}

#[test]
fn target_json_and_refusals() {
    let v = json_of(&navi(&[
        "target",
        "--entry-mm",
        "1700,-50,150",
        "--target-mm",
        "1760,-40,200",
        "--json",
    ]));
    for key in [
        "depth_mm",
        "entry_error_mm",
        "axis_error_deg",
        "phi_rad",
        "theta_rad",
    ] {
        assert!(v[key].is_number(), "{key} missing in {v}");
    }
    assert_eq!(v["q_rad"].as_array().unwrap().len(), 6);
    let depth = (60f64 * 60.0 + 10.0 * 10.0 + 50.0 * 50.0).sqrt();
    assert!((f(&v["depth_mm"]) - depth).abs() < 1e-9);
    assert!(f(&v["entry_error_mm"]) < 1e-3);
    // The joints really put the needle tip at the entry.
    let q: Vec<f64> = v["q_rad"].as_array().unwrap().iter().map(f).collect();
    let mut qa = [0.0; 6];
    qa.copy_from_slice(&q);
    let tip = NaviModel::nominal()
        .tool_in_base(&JointVector(qa))
        .unwrap()
        .translation_mm;
    assert!((tip - nalgebra::Vector3::new(1700.0, -50.0, 150.0)).norm() < 1e-3);

    let short = navi(&[
        "target",
        "--entry-mm",
        "1700,-50,150",
        "--target-mm",
        "1701,-50,150",
        "--json",
    ]);
    assert!(!short.status.success());
    assert!(short.stdout.is_empty());
    assert!(String::from_utf8_lossy(&short.stderr).contains("shorter"));
    let far = navi(&["target", "--entry-mm=-4000,0,0", "--target-mm=-4100,0,0"]);
    assert!(!far.status.success());
    assert!(String::from_utf8_lossy(&far.stderr).contains("out of reach"));
    // --execute needs the arm: without one it fails with the link's reason
    // and prints no plan.
    let exec = navi(&[
        "--port",
        "/nonexistent/navi-master",
        "target",
        "--entry-mm",
        "1700,-50,150",
        "--target-mm",
        "1760,-40,200",
        "--execute",
        "--json",
    ]);
    assert!(!exec.status.success());
    assert!(exec.stdout.is_empty());
    assert!(String::from_utf8_lossy(&exec.stderr).contains("/nonexistent/navi-master"));
}

#[test]
fn calibrate_csv_writes_params_and_reports() {
    let d = generate(
        &DatasetSpec {
            seed: 5,
            ..Default::default()
        },
        &JointLimits::default(),
    );
    let csv = tmp("poses.csv");
    let out = tmp("calibrated.json");
    std::fs::write(&csv, to_csv(&d.measurements)).unwrap();
    let v = json_of(&navi(&[
        "calibrate",
        "--poses",
        csv.to_str().unwrap(),
        "--params-out",
        out.to_str().unwrap(),
        "--json",
    ]));
    let identified = v["identified"].as_array().unwrap().len();
    let fixed = v["fixed"].as_array().unwrap().len();
    assert_eq!(identified + fixed, 36);
    assert_eq!(v["rank"].as_u64().unwrap() as usize, identified);
    assert!(f(&v["condition"]) >= 1.0);
    assert!(f(&v["before"]["mean_mm"]) > 1.0);
    assert!(f(&v["after"]["mean_mm"]) < 0.15);
    for k in ["mean_mm", "std_mm", "max_mm"] {
        assert!(v["after"][k].is_number());
    }
    // The written parameters predict held-out poses (through fk --params).
    let m = &d.held_out[0];
    let q: Vec<String> = m.q_rad.0.iter().map(|x| format!("{x}")).collect();
    let fk = json_of(&navi(&[
        "fk",
        "--q-rad",
        &q.join(","),
        "--params",
        out.to_str().unwrap(),
        "--json",
    ]));
    let p = fk["position_mm"].as_array().unwrap();
    let truth = d.held_out_true_mm[0];
    let err = ((f(&p[0]) - truth.x).powi(2)
        + (f(&p[1]) - truth.y).powi(2)
        + (f(&p[2]) - truth.z).powi(2))
    .sqrt();
    assert!(err < 0.3, "held-out error {err} mm");

    // Position-only CSV (9 columns) works too; a bad header is refused.
    let d2 = generate(
        &DatasetSpec {
            seed: 6,
            with_rotation: false,
            ..Default::default()
        },
        &JointLimits::default(),
    );
    std::fs::write(&csv, to_csv(&d2.measurements)).unwrap();
    let v = json_of(&navi(&[
        "calibrate",
        "--poses",
        csv.to_str().unwrap(),
        "--params-out",
        out.to_str().unwrap(),
        "--json",
    ]));
    assert!(v["fixed"]
        .as_array()
        .unwrap()
        .iter()
        .any(|x| x.as_u64() == Some(36)));
    std::fs::write(&csv, "a,b,c\n1,2,3\n").unwrap();
    let bad = navi(&[
        "calibrate",
        "--poses",
        csv.to_str().unwrap(),
        "--params-out",
        out.to_str().unwrap(),
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("header"));
}

#[test]
fn calib_dataset_then_calibrate_round_trip() {
    let poses = tmp("gen-poses.csv");
    let held = tmp("gen-held.csv");
    let truth = tmp("gen-truth.json");
    let out = tmp("gen-calibrated.json");
    let v = json_of(&navi(&[
        "calib-dataset",
        "--seed",
        "9",
        "--poses",
        "60",
        "--out",
        poses.to_str().unwrap(),
        "--held-out",
        held.to_str().unwrap(),
        "--truth-out",
        truth.to_str().unwrap(),
        "--json",
    ]));
    assert_eq!(v["poses"].as_u64(), Some(60));
    let text = std::fs::read_to_string(&poses).unwrap();
    assert_eq!(text.lines().count(), 61);
    assert!(
        text.starts_with("q1_rad,q2_rad,q3_rad,q4_rad,q5_rad,q6_rad,x_mm,y_mm,z_mm,qw,qx,qy,qz")
    );
    let truth_json: Value =
        serde_json::from_str(&std::fs::read_to_string(&truth).unwrap()).unwrap();
    let dk = truth_json["dk"].as_array().unwrap();
    assert_eq!(dk.len(), 36);
    assert!(dk.iter().any(|v| f(v) != 0.0));
    let v = json_of(&navi(&[
        "calibrate",
        "--poses",
        poses.to_str().unwrap(),
        "--params-out",
        out.to_str().unwrap(),
        "--json",
    ]));
    assert!(f(&v["after"]["mean_mm"]) < f(&v["before"]["mean_mm"]));
}

/// The emulated arm (`navi sim`), killed when dropped.
struct Sim {
    child: std::process::Child,
    port: String,
}

impl Sim {
    fn start() -> Sim {
        use std::io::BufRead;
        let mut child = Command::new(env!("CARGO_BIN_EXE_navi"))
            .args(["sim", "--seed", "3"])
            .stdin(std::process::Stdio::piped())
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("start navi sim");
        let stdout = child.stdout.take().expect("sim stdout");
        let mut line = String::new();
        std::io::BufReader::new(stdout)
            .read_line(&mut line)
            .expect("read the sim's port line");
        let port = line
            .strip_prefix("port ")
            .map(|p| p.trim().to_string())
            .unwrap_or_else(|| panic!("sim printed {line:?}, expected `port <path>`"));
        Sim { child, port }
    }
}

impl Drop for Sim {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[test]
fn target_execute_moves_the_emulated_arm_and_reports_the_encoders() {
    let sim = Sim::start();
    let entry = nalgebra::Vector3::new(1700.0, -50.0, 150.0);
    let v = json_of(&navi(&[
        "--port",
        &sim.port,
        "--json",
        "target",
        "--entry-mm",
        "1700,-50,150",
        "--target-mm",
        "1760,-40,200",
        "--execute",
    ]));
    let reached = &v["reached"];
    assert!(reached.is_object(), "{v}");
    let q_planned: Vec<f64> = v["q_rad"].as_array().unwrap().iter().map(f).collect();
    let q_reached: Vec<f64> = reached["q_rad"].as_array().unwrap().iter().map(f).collect();
    // Within a few encoder counts / motor steps of the plan.
    for (a, b) in q_planned.iter().zip(&q_reached) {
        assert!(
            (a - b).abs() < 2e-3,
            "planned {q_planned:?} reached {q_reached:?}"
        );
    }
    let p = reached["position_mm"].as_array().unwrap();
    let tip = nalgebra::Vector3::new(f(&p[0]), f(&p[1]), f(&p[2]));
    assert!((tip - entry).norm() < 1.0, "reached {tip:?}");
    assert!((f(&reached["entry_error_mm"]) - (tip - entry).norm()).abs() < 1e-9);
    assert!(f(&reached["axis_error_deg"]) < 0.5);
}

fn calibrate_refusal(name: &str, csv_text: &str) -> String {
    let csv = tmp(&format!("{name}.csv"));
    let out = tmp(&format!("{name}.json"));
    std::fs::write(&csv, csv_text).unwrap();
    let _ = std::fs::remove_file(&out);
    let r = navi(&[
        "calibrate",
        "--poses",
        csv.to_str().unwrap(),
        "--params-out",
        out.to_str().unwrap(),
    ]);
    assert!(!r.status.success(), "{name}: accepted");
    assert!(!out.exists(), "{name}: parameters written anyway");
    String::from_utf8_lossy(&r.stderr).into_owned()
}

#[test]
fn calibrate_refuses_identical_poses_metres_and_non_unit_quaternions() {
    let d = generate(
        &DatasetSpec {
            seed: 9,
            ..Default::default()
        },
        &JointLimits::default(),
    );
    let same = vec![d.measurements[0]; 180];
    let e = calibrate_refusal("same", &to_csv(&same));
    assert!(e.contains("rank 6 of 36") && e.contains("distinct"), "{e}");

    let metres: Vec<_> = d
        .measurements
        .iter()
        .map(|m| navi::kinematics::calibration::Measurement {
            position_mm: m.position_mm / 1000.0,
            ..*m
        })
        .collect();
    let e = calibrate_refusal("metres", &to_csv(&metres));
    assert!(
        e.contains("positions look like metres; give millimetres"),
        "{e}"
    );

    // qw = 5 on the third data row (line 4 of the file).
    let text = to_csv(&d.measurements);
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let mut fields: Vec<String> = lines[3].split(',').map(str::to_string).collect();
    fields[9] = "5".to_string();
    lines[3] = fields.join(",");
    let e = calibrate_refusal("quaternion", &(lines.join("\n") + "\n"));
    assert!(e.contains("line 4") && e.contains("unit quaternion"), "{e}");
}

#[test]
fn target_refuses_absurd_coordinates_and_never_executes_them() {
    for execute in [false, true] {
        let mut args = vec![
            "--port",
            "/nonexistent/navi-master",
            "target",
            "--entry-mm",
            "1700,-50,150",
            "--target-mm",
            "1e308,-1e308,1e308",
            "--json",
        ];
        if execute {
            args.push("--execute");
        }
        let out = navi(&args);
        assert!(!out.status.success());
        assert!(out.stdout.is_empty());
        let e = String::from_utf8_lossy(&out.stderr);
        // Refused by the plan, before any attempt to reach the arm.
        assert!(e.contains("reach of 2807") && e.contains("mm"), "{e}");
        assert!(!e.contains("nonexistent"), "{e}");
    }
    let out = navi(&[
        "target",
        "--entry-mm=1e308,-1e308,1e308",
        "--target-mm=1700,-50,150",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("out of reach"));
    let out = navi(&[
        "target",
        "--entry-mm=1700,-50,150",
        "--target-mm=1700,-50,100",
        "--from-q-rad=0,0,0,0,2.5,0",
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("q5"));
}

#[test]
fn target_plans_inside_the_arm_configuration_limits() {
    // Issue 9 #5: a needle straight down used to plan q6 = pi, which the
    // joint refused. Exactly vertical it needs q6 at the encoder's wrap
    // (outside +-179 deg): refused, saying so; tilted 1.1 deg it is planned
    // inside the limits.
    let out = navi(&[
        "target",
        "--entry-mm",
        "1700,-50,150",
        "--target-mm",
        "1700,-50,100",
    ]);
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(e.contains("q6") && e.contains("beyond its limits"), "{e}");
    let v = json_of(&navi(&[
        "target",
        "--entry-mm",
        "1700,-50,150",
        "--target-mm",
        "1700,-49,100",
        "--json",
    ]));
    let q6 = f(&v["q_rad"][5]);
    let cfg = navi::arm_config::ArmConfig::default();
    assert!(
        q6 >= cfg.joints[5].min_rad() && q6 <= cfg.joints[5].max_rad(),
        "{q6}"
    );
    // A file that narrows q6 makes the same needle impossible, with the reason.
    let toml = tmp("narrow.toml");
    std::fs::write(
        &toml,
        "[[joint]]\n[[joint]]\n[[joint]]\n[[joint]]\n[[joint]]\n[[joint]]\nmin_deg = -90\nmax_deg = 90\n",
    )
    .unwrap();
    let out = navi(&[
        "target",
        "--entry-mm",
        "1700,-50,150",
        "--target-mm",
        "1700,-50,100",
        "--arm-config",
        toml.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    // The other wrist branch needs q5 = -135 deg: the nearer reason is named.
    assert!(e.contains("q5") && e.contains("beyond its limits"), "{e}");
    // fk says when angles are outside the file's limits; ik honours them.
    let v = json_of(&navi(&[
        "fk",
        "--q-rad",
        "0,0,0,0,0,2",
        "--arm-config",
        toml.to_str().unwrap(),
        "--json",
    ]));
    assert!(v["outside_limits"].as_str().unwrap().contains("q6"), "{v}");
    let v = json_of(&navi(&["fk", "--q-rad", "0,0,0,0,0,2", "--json"]));
    assert!(v["outside_limits"].is_null());
    let bad = navi(&[
        "fk",
        "--q-rad",
        "0,0,0,0,0,0",
        "--arm-config",
        "/nonexistent.toml",
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("/nonexistent.toml"));
}

#[test]
fn target_plans_the_approach_and_reads_the_needle_parameters() {
    let base = [
        "--json",
        "target",
        "--entry-mm",
        "1700,-50,150",
        "--target-mm",
        "1760,-40,200",
    ];
    let v = json_of(&navi(&base));
    let ap = &v["approach"];
    assert_eq!(f(&ap["standoff_mm"]), 30.0, "{ap}");
    let n = ap["waypoints_q_rad"].as_array().unwrap().len();
    assert!(n >= 3, "{ap}");
    assert_eq!(f(&ap["waypoints_standoff_mm"][0]), 30.0);
    assert!(f(&ap["max_axis_distance_mm"]) <= f(&ap["axis_tolerance_mm"]));
    assert_eq!(ap["waypoints_q_rad"][n - 1], v["q_rad"]);
    let mut direct = base.to_vec();
    direct.extend(["--approach-mm", "0"]);
    let v0 = json_of(&navi(&direct));
    assert_eq!(
        v0["approach"]["waypoints_q_rad"].as_array().unwrap().len(),
        1
    );
    let mut bad = base.to_vec();
    bad.extend(["--approach-mm", "-5"]);
    let out = navi(&bad);
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("--approach-mm -5") && e.contains("0 (direct move)"),
        "{e}"
    );

    // A needle 2 mm off along tool y: the plan moves the tool so the needle
    // tip (not the tool origin) is at the entry point.
    let path = tmp("needle.json");
    std::fs::write(
        &path,
        serde_json::json!({"dk": vec![0.0; 36], "needle": [0.0, 2.0, 0.0, 0.0, 0.0, 0.0]})
            .to_string(),
    )
    .unwrap();
    let mut with = base.to_vec();
    with.extend(["--params", path.to_str().unwrap()]);
    let vn = json_of(&navi(&with));
    assert_eq!(vn["needle_position_mm"], v["needle_position_mm"]);
    assert_ne!(vn["q_rad"], v["q_rad"]);
    let q: Vec<f64> = vn["q_rad"].as_array().unwrap().iter().map(f).collect();
    let tool = NaviModel::nominal()
        .tool_in_base(&JointVector(<[f64; 6]>::try_from(q.as_slice()).unwrap()))
        .unwrap();
    let entry = nalgebra::Vector3::new(1700.0, -50.0, 150.0);
    assert!(((tool.translation_mm - entry).norm() - 2.0).abs() < 1e-3);
    std::fs::write(
        &path,
        serde_json::json!({"dk": vec![0.0; 36], "needle": [1, 2]}).to_string(),
    )
    .unwrap();
    let out = navi(&with);
    assert!(!out.status.success());
    let e = String::from_utf8_lossy(&out.stderr);
    assert!(
        e.contains("\"needle\" must be an array of 6 numbers"),
        "{e}"
    );
}

#[test]
fn calibrate_needle_identifies_the_needle_with_the_arm_fixed() {
    use navi::kinematics::needle::needle_in_base;
    use navi::kinematics::NeedleParams;
    let truth = NeedleParams([0.5, -0.3, 0.8, 0.004, 0.006, -0.002]);
    let d = generate(
        &DatasetSpec {
            seed: 12,
            ..Default::default()
        },
        &JointLimits::default(),
    );
    let model = NaviModel::nominal();
    let m: Vec<_> = d
        .measurements
        .iter()
        .map(|x| {
            let n = needle_in_base(&model, &truth, &x.q_rad).unwrap();
            navi::kinematics::calibration::Measurement {
                q_rad: x.q_rad,
                position_mm: n.translation_mm,
                rotation: Some(n.rotation),
            }
        })
        .collect();
    let csv = tmp("needle.csv");
    let out = tmp("needle-out.json");
    std::fs::write(&csv, to_csv(&m)).unwrap();
    let v = json_of(&navi(&[
        "--json",
        "calibrate",
        "--needle",
        "--poses",
        csv.to_str().unwrap(),
        "--params-out",
        out.to_str().unwrap(),
    ]));
    assert_eq!(v["identified_dn"], serde_json::json!([1, 2, 3, 4, 5, 6]));
    assert!(
        v["identifiability"]
            .as_str()
            .unwrap()
            .starts_with("full poses: identifies dn1, dn2, dn3, dn4, dn5, dn6"),
        "{v}"
    );
    let written: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(written["dk"].as_array().unwrap().len(), 36);
    for (i, x) in written["needle"].as_array().unwrap().iter().enumerate() {
        // The CSV carries rotations as quaternions to limited digits.
        assert!((f(x) - truth.0[i]).abs() < 1e-4, "dn{}: {x}", i + 1);
    }
}
