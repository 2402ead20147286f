//! `navi report`: every kind renders from a fixture (made here by the
//! commands whose output it reads, or the checked-in hand-eye table), the
//! HTML references figure files that exist and are SVG with drawn content,
//! and bad input is refused with a reason and writes nothing.

use std::path::{Path, PathBuf};
use std::process::Command;

const NAVI: &str = env!("CARGO_BIN_EXE_navi");

struct Dir(PathBuf);
impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}
fn dir(tag: &str) -> Dir {
    let d = std::env::temp_dir().join(format!("navi-report-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    Dir(d)
}

fn navi(args: &[&str], cwd: &Path) -> std::process::Output {
    Command::new(NAVI)
        .args(args)
        .current_dir(cwd)
        .output()
        .unwrap()
}

/// Runs the report and checks the HTML and every figure it references.
fn renders(kind: &str, inputs: &[&str], cwd: &Path, figures: usize) -> String {
    let mut args = vec!["report", kind];
    for i in inputs {
        args.extend(["--input", i]);
    }
    args.extend(["--out", "out/report.html"]);
    std::fs::create_dir_all(cwd.join("out")).unwrap();
    let o = navi(&args, cwd);
    assert!(
        o.status.success(),
        "{kind}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let html = std::fs::read_to_string(cwd.join("out/report.html")).unwrap();
    let srcs: Vec<&str> = html
        .split("<img src=\"")
        .skip(1)
        .map(|s| s.split('"').next().unwrap())
        .collect();
    assert_eq!(srcs.len(), figures, "{kind}: {html}");
    for s in srcs {
        let svg = std::fs::read_to_string(cwd.join("out").join(s)).unwrap();
        assert!(svg.starts_with("<svg"), "{s}");
        assert!(
            svg.matches("<rect").count()
                + svg.matches("<polyline").count()
                + svg.matches("<circle").count()
                > 5,
            "{s} has drawn content"
        );
    }
    html
}

#[test]
fn every_kind_renders_from_a_fixture() {
    let d = dir("kinds");
    let p = &d.0;
    assert!(
        navi(&["calib-dataset", "--poses", "40", "--out", "poses.csv"], p)
            .status
            .success()
    );
    let html = renders("calibration", &["poses.csv"], p, 3);
    assert!(html.contains("after: mean") && html.contains("standard error"));

    // The calibrate --json summary: one figure, and it says what is missing.
    let o = navi(
        &[
            "--json",
            "calibrate",
            "--poses",
            "poses.csv",
            "--params-out",
            "k.json",
        ],
        p,
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    std::fs::write(p.join("cal.json"), &o.stdout).unwrap();
    let html = renders("calibration", &["cal.json"], p, 1);
    assert!(html.contains("no per-pose residuals"));

    let o = navi(&["--json", "bus-budget"], p);
    std::fs::write(p.join("bus.json"), &o.stdout).unwrap();
    let html = renders("bus", &["bus.json"], p, 1);
    assert!(html.contains("782.5 us"), "{html}");

    let table = concat!(env!("CARGO_MANIFEST_DIR"), "/handeye/docs/table41.csv");
    let html = renders("handeye", &[table], p, 2);
    assert!(html.contains("simultaneous"));

    // Trial outputs in the keys trial-fluoro and trial ct share.
    for (name, sphere, errors) in [
        ("t2.json", 2.0, [0.4, 1.5, 1.2]),
        ("t10.json", 10.0, [0.4, 1.5, 6.0]),
    ] {
        let hits = errors.iter().filter(|e| **e <= sphere / 2.0).count();
        let v = serde_json::json!({
            "trials": 3, "hits": hits, "config": {"sphere_mm": sphere},
            "error_mm": {"mean": 0.0, "rms": 0.0, "max": 0.0},
            "per_trial": errors.iter().map(|e| serde_json::json!({"error_mm": e, "hit": *e <= sphere / 2.0})).collect::<Vec<_>>(),
        });
        std::fs::write(p.join(name), v.to_string()).unwrap();
    }
    let html = renders("trial", &["t10.json", "t2.json"], p, 1);
    // Rows sorted by sphere size: 2 mm (1 hit of 3) before 10 mm (2 of 3).
    let i2 = html
        .find("<td>2</td><td>3</td><td>1</td>")
        .expect("2 mm row");
    let i10 = html
        .find("<td>10</td><td>3</td><td>2</td>")
        .expect("10 mm row");
    assert!(i2 < i10);
}

#[test]
fn bad_input_is_refused_with_a_reason_and_writes_nothing() {
    let d = dir("bad");
    let p = &d.0;
    std::fs::write(p.join("junk.json"), "{\"trials\": 3}").unwrap();
    std::fs::write(p.join("notjson.json"), "[1, 2").unwrap();
    std::fs::write(
        p.join("bus.json"),
        r#"{"joints": 6, "clock_hz": 400000, "cycle_us": 12.0}"#,
    )
    .unwrap();
    std::fs::write(p.join("he.csv"), "poses,method\n10,x\n").unwrap();
    std::fs::write(p.join("poses.csv"), "q1,q2\nnot,numbers\n").unwrap();
    for (kind, input, reason) in [
        ("trial", "junk.json", "sphere"),
        ("trial", "notjson.json", "not JSON"),
        ("trial", "missing.json", "cannot read"),
        ("bus", "bus.json", "timing model"),
        ("bus", "junk.json", "joints"),
        ("handeye", "he.csv", "rot_deg_mean"),
        ("calibration", "poses.csv", "poses CSV"),
        ("calibration", "junk.json", "before"),
    ] {
        let o = navi(&["report", kind, "--input", input, "--out", "r.html"], p);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{kind} {input} refused");
        assert!(
            err.contains(reason) && err.contains(input),
            "{kind} {input}: {err}"
        );
        assert!(!p.join("r.html").exists(), "nothing written");
    }
}
