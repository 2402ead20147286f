//! `navi handeye`, `navi handeye collect` and `navi pivot` as a user runs
//! them: the issue's CSV and JSON formats, refusals, and the end-to-end
//! path on the emulated arm (collect with a simulated tracker and a hidden
//! truth, then calibrate and recover it), in-process and through
//! `navi serve --emulated`.

use navi_handeye::data::{pivot_to_csv, poses_to_csv, POSES_HEADER};
use navi_handeye::sim::{Rng, Scenario};
use serde_json::Value;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};

const NAVI: &str = env!("CARGO_BIN_EXE_navi");

/// One emulated arm at a time (each runs in real time against the
/// master's watchdog; two on a loaded machine starve each other).
static ONE_ARM: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("navi-handeye-cli-{}-{tag}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn navi(args: &[&str]) -> Output {
    Command::new(NAVI).args(args).output().expect("navi runs")
}

fn ok_json(args: &[&str]) -> Value {
    let out = navi(args);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stdout)))
}

fn matrix(v: &Value) -> [[f64; 4]; 4] {
    let mut m = [[0.0; 4]; 4];
    for (i, row) in v.as_array().expect("4 rows").iter().enumerate() {
        for (j, x) in row.as_array().expect("4 columns").iter().enumerate() {
            m[i][j] = x.as_f64().unwrap();
        }
    }
    m
}

fn max_diff(a: &Value, b: &Value) -> (f64, f64) {
    let (a, b) = (matrix(a), matrix(b));
    let mut rot: f64 = 0.0;
    let mut trans: f64 = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            rot = rot.max((a[i][j] - b[i][j]).abs());
        }
        trans = trans.max((a[i][3] - b[i][3]).abs());
    }
    (rot, trans)
}

fn truth_json(s: &Scenario) -> Value {
    serde_json::json!({
        "base_in_ref": navi_handeye::se3::to_rows(&s.truth.base_in_ref),
        "tool_in_ee": navi_handeye::se3::to_rows(&s.truth.tool_in_ee),
    })
}

#[test]
fn handeye_json_has_the_issue_keys_and_recovers_exact_data() {
    let d = dir("json");
    let s = Scenario::thesis_like();
    let (noisy, exact) = s.draw(20, 4);
    let exact_csv = d.join("exact.csv");
    std::fs::write(&exact_csv, poses_to_csv(&exact)).unwrap();
    let p = exact_csv.to_str().unwrap();
    let truth = truth_json(&s);
    for method in ["separable", "simultaneous", "refined"] {
        let v = ok_json(&["handeye", "--poses", p, "--method", method, "--json"]);
        assert_eq!(v["method"], method);
        for key in ["base_in_ref", "tool_in_ee"] {
            let (r, t) = max_diff(&v[key], &truth[key]);
            assert!(r < 1e-9 && t < 1e-8, "{method} {key}: {r:e} {t:e}");
            assert_eq!(matrix(&v[key])[3], [0.0, 0.0, 0.0, 1.0]);
        }
        for k in ["rot_deg", "trans_mm"] {
            assert!(v["residual"][k]["mean"].as_f64().unwrap() < 1e-8);
            assert!(v["residual"][k]["max"].as_f64().unwrap() < 1e-8);
        }
    }
    for method in ["park", "refined"] {
        let v = ok_json(&[
            "handeye", "--axxb", "--poses", p, "--method", method, "--json",
        ]);
        let (r, t) = max_diff(&v["tool_in_ee"], &truth["tool_in_ee"]);
        assert!(r < 1e-9 && t < 1e-8, "axxb {method}: {r:e} {t:e}");
    }
    // Noisy: the refined residual is about the tracker noise.
    let noisy_csv = d.join("noisy.csv");
    std::fs::write(&noisy_csv, poses_to_csv(&noisy)).unwrap();
    let v = ok_json(&["handeye", "--poses", noisy_csv.to_str().unwrap(), "--json"]);
    assert_eq!(v["method"], "refined");
    let mean_mm = v["residual"]["trans_mm"]["mean"].as_f64().unwrap();
    assert!(mean_mm > 0.1 && mean_mm < 1.0, "{mean_mm}");
    let text = navi(&["handeye", "--poses", noisy_csv.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&text.stdout).contains("residual rotation"));
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn bad_input_is_refused_with_a_reason() {
    let d = dir("bad");
    let s = Scenario::thesis_like();
    let (noisy, _) = s.draw(3, 1);
    let few = d.join("few.csv");
    std::fs::write(&few, poses_to_csv(&noisy)).unwrap();
    let out = navi(&["handeye", "--poses", few.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("at least 4"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let bad = d.join("bad.csv");
    std::fs::write(
        &bad,
        format!("{POSES_HEADER}\n1,0,0,0,1,2,3,1,0,0,0,1,2,x\n"),
    )
    .unwrap();
    let out = navi(&["handeye", "--poses", bad.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("line 2"));
    let out = navi(&[
        "handeye",
        "--poses",
        few.to_str().unwrap(),
        "--method",
        "park",
    ]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("--axxb"));
    let out = navi(&["handeye"]);
    assert!(!out.status.success());
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn pivot_cli_finds_the_tip() {
    let d = dir("pivot");
    let tip = nalgebra::Vector3::new(-1.0, 2.0, 150.0);
    let pivot = nalgebra::Vector3::new(20.0, -30.0, -900.0);
    let mut rng = Rng::new(3);
    let poses: Vec<_> = (0..20)
        .map(|_| {
            let r = nalgebra::UnitQuaternion::from_scaled_axis(rng.unit3() * rng.range(0.1, 0.6));
            nalgebra::Isometry3::from_parts((pivot - r * tip).into(), r)
        })
        .collect();
    let f = d.join("pivot.csv");
    std::fs::write(&f, pivot_to_csv(&poses)).unwrap();
    for method in ["linear", "refined"] {
        let v = ok_json(&[
            "pivot",
            "--poses",
            f.to_str().unwrap(),
            "--method",
            method,
            "--json",
        ]);
        assert_eq!(v["method"], method);
        let t: Vec<f64> = v["tip_in_tool_mm"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        assert!(
            (t[0] - tip.x).abs() < 1e-9 && (t[2] - tip.z).abs() < 1e-9,
            "{t:?}"
        );
        assert!(v["rms_mm"].as_f64().unwrap() < 1e-9);
    }
    std::fs::remove_dir_all(&d).ok();
}

fn collect_and_calibrate(
    extra: &[&str],
    d: &Path,
    method: &str,
    poses: &str,
    seed: &str,
) -> (Value, Value) {
    let out_csv = d.join("poses.csv");
    let truth = d.join("truth.json");
    let mut args = vec![
        "handeye",
        "collect",
        "--out",
        out_csv.to_str().unwrap(),
        "--poses",
        poses,
        "--seed",
        seed,
        "--truth-out",
        truth.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let out = navi(&args);
    assert!(
        out.status.success(),
        "collect: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&out_csv).unwrap();
    assert!(text.starts_with(POSES_HEADER));
    assert_eq!(text.lines().count(), 1 + poses.parse::<usize>().unwrap());
    let v = ok_json(&[
        "handeye",
        "--poses",
        out_csv.to_str().unwrap(),
        "--method",
        method,
        "--json",
    ]);
    let truth: Value = serde_json::from_str(&std::fs::read_to_string(&truth).unwrap()).unwrap();
    (v, truth)
}

#[test]
fn collect_on_the_emulated_arm_then_handeye_recovers_the_hidden_truth() {
    let _one = ONE_ARM.lock().unwrap_or_else(|e| e.into_inner());
    let d = dir("e2e");
    // Default tracker noise 0.25 mm / 0.1 deg, 10 poses, refined.
    let (v, truth) = collect_and_calibrate(&["--emulated"], &d, "refined", "10", "21");
    let (r_tool, t_tool) = max_diff(&v["tool_in_ee"], &truth["tool_in_ee"]);
    let (r_base, t_base) = max_diff(&v["base_in_ref"], &truth["base_in_ref"]);
    eprintln!("emulated, 10 poses, noisy: tool {r_tool:.2e} / {t_tool:.3} mm, base {r_base:.2e} / {t_base:.3} mm");
    // A rotation entry error of 5e-3 is about 0.3 deg; the base is 1.7 m
    // from the end-effector, so its position carries that lever.
    assert!(r_tool < 5e-3 && t_tool < 2.0, "tool_in_ee off the truth");
    assert!(r_base < 5e-3 && t_base < 10.0, "base_in_ref off the truth");
    let mean_mm = v["residual"]["trans_mm"]["mean"].as_f64().unwrap();
    assert!(mean_mm > 0.1 && mean_mm < 1.0, "{mean_mm}");
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn collect_through_navi_serve_without_noise_recovers_the_truth_exactly() {
    let _one = ONE_ARM.lock().unwrap_or_else(|e| e.into_inner());
    let d = dir("serve");
    let sock = d.join("navi.sock");
    let mut server = Command::new(NAVI)
        .args(["serve", "--emulated", "--socket", sock.to_str().unwrap()])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("navi serve starts");
    let mut line = String::new();
    BufReader::new(server.stdout.take().unwrap())
        .read_line(&mut line)
        .unwrap();
    assert!(line.starts_with("socket "), "{line}");
    let (v, truth) = collect_and_calibrate(
        &[
            "--server",
            sock.to_str().unwrap(),
            "--tracker-noise-mm",
            "0",
            "--tracker-noise-deg",
            "0",
        ],
        &d,
        "separable",
        "6",
        "8",
    );
    let _ = server.kill();
    let _ = server.wait();
    for key in ["base_in_ref", "tool_in_ee"] {
        let (r, t) = max_diff(&v[key], &truth[key]);
        assert!(r < 1e-9 && t < 1e-7, "{key}: {r:e} {t:e} mm");
    }
    std::fs::remove_dir_all(&d).ok();
}
