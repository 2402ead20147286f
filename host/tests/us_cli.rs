//! `navi us render` then `navi us track --json` as a user runs them: the
//! JSON-lines format of the issue, dropout frames reported as such, bad
//! PNG frames and bad arguments refused with a reason.

use std::path::PathBuf;
use std::process::Command;

const NAVI: &str = env!("CARGO_BIN_EXE_navi");

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("navi-us-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn render_then_track_prints_one_json_line_per_frame() {
    let dir = scratch("cli");
    let out = Command::new(NAVI)
        .args([
            "us", "render", "--seed", "2", "--frames", "12", "--size", "160x128",
        ])
        .args(["--radius-mm", "3", "--dropout", "0.2", "--out"])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let truth: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("truth.json")).unwrap()).unwrap();
    let tframes = truth["frames"].as_array().unwrap();
    assert_eq!(tframes.len(), 12);
    assert!(
        tframes.iter().any(|f| f["dropout"] == true),
        "seed 2 has a dropout"
    );
    let out = Command::new(NAVI)
        .args([
            "us",
            "track",
            "--radius-mm",
            "2.6,3.4",
            "--pixel-mm",
            "0.2",
            "--json",
        ])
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
        .map(|l| serde_json::from_str(l).expect("JSON line"))
        .collect();
    assert_eq!(lines.len(), 12);
    for (i, (l, t)) in lines.iter().zip(tframes).enumerate() {
        assert_eq!(l["frame"], i);
        for key in ["center_px", "radius_px", "filtered_center_px"] {
            assert!(l.get(key).is_some(), "frame {i}: no {key}: {l}");
        }
        if t["dropout"] == true {
            assert!(l["center_px"].is_null(), "frame {i}: {l}");
            // Black, or only the faint near-field band (in the crop or not).
            let why = &l["no_detection"]["reason"];
            assert!(
                why == "empty_image" || why == "low_support",
                "frame {i}: {l}"
            );
        } else if let Some(c) = l["center_px"].as_array() {
            let (u, v) = (c[0].as_f64().unwrap(), c[1].as_f64().unwrap());
            let tc = t["center_px"].as_array().unwrap();
            let e = (u - tc[0].as_f64().unwrap()).hypot(v - tc[1].as_f64().unwrap());
            assert!(e < 2.5, "frame {i}: {l} vs {t}");
            assert!(l["filtered_center_px"].is_array());
        }
    }
    let detected = lines.iter().filter(|l| l["center_px"].is_array()).count();
    assert!(detected >= 8, "{detected} of 12");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_bad_png_frame_is_refused_with_a_reason() {
    let dir = scratch("badpng");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("frame_0000.png"), b"\x89PNG\r\n\x1a\ngarbage").unwrap();
    let out = Command::new(NAVI)
        .args([
            "us",
            "track",
            "--radius-mm",
            "3,4",
            "--pixel-mm",
            "0.2",
            "--images",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("frame 0") && err.contains("PNG"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_arguments_are_refused_with_a_reason() {
    let dir = scratch("args");
    std::fs::create_dir_all(&dir).unwrap();
    for (radius, pixel, want) in [
        ("4,3", "0.2", "radius interval"),
        ("3", "0.2", "R1,R2"),
        ("3,4", "0", "pixel size"),
    ] {
        let out = Command::new(NAVI)
            .args([
                "us",
                "track",
                "--radius-mm",
                radius,
                "--pixel-mm",
                pixel,
                "--images",
            ])
            .arg(&dir)
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want), "{radius} {pixel}: {err}");
    }
    let out = Command::new(NAVI)
        .args([
            "us",
            "track",
            "--radius-mm",
            "3,4",
            "--pixel-mm",
            "0.2",
            "--images",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("no PNG frames"));
    std::fs::remove_dir_all(&dir).unwrap();
}
