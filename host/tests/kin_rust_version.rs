//! The workspace's declared `rust-version` is the real minimum: at least
//! the highest `rust-version` any resolved dependency declares (issue 17:
//! it said 1.85 while nalgebra 0.34 needs 1.87). Reads `cargo metadata`
//! offline from the lock file for this platform; nothing is downloaded.

use std::process::Command;

fn version(v: &str) -> Vec<u64> {
    v.split('.').map(|p| p.parse().unwrap_or(0)).collect()
}

#[test]
fn declared_rust_version_covers_every_dependency() {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    // Only this platform's dependencies: those are the ones built (and so
    // on disk); the others (e.g. Windows-only crates) may never have been
    // downloaded, and offline metadata would fail on them.
    let rustc = std::env::var("RUSTC").unwrap_or_else(|_| "rustc".into());
    let vv = Command::new(rustc)
        .arg("-vV")
        .output()
        .expect("rustc -vV runs");
    let host = String::from_utf8_lossy(&vv.stdout)
        .lines()
        .find_map(|l| l.strip_prefix("host: ").map(str::to_owned))
        .expect("rustc -vV names the host");
    let out = Command::new(cargo)
        .args(["metadata", "--format-version", "1", "--offline", "--locked"])
        .args(["--filter-platform", &host])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo metadata runs");
    assert!(
        out.status.success(),
        "cargo metadata: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let m: serde_json::Value = serde_json::from_slice(&out.stdout).expect("metadata JSON");
    let members: Vec<&str> = m["workspace_members"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|v| v.as_str())
        .collect();
    let packages = m["packages"].as_array().unwrap();
    let declared = packages
        .iter()
        .find(|p| p["name"] == "navi")
        .and_then(|p| p["rust_version"].as_str())
        .expect("navi declares rust-version");
    // Every member inherits the workspace value.
    for p in packages
        .iter()
        .filter(|p| members.contains(&p["id"].as_str().unwrap_or("")))
    {
        assert_eq!(p["rust_version"].as_str(), Some(declared), "{}", p["name"]);
    }
    let (needed, by) = packages
        .iter()
        .filter(|p| !members.contains(&p["id"].as_str().unwrap_or("")))
        .filter_map(|p| Some((p["rust_version"].as_str()?, p["name"].as_str()?)))
        .max_by(|a, b| version(a.0).cmp(&version(b.0)))
        .expect("some dependency declares one");
    assert!(
        version(declared) >= version(needed),
        "the workspace declares rust-version {declared}, but {by} needs {needed}: raise it in Cargo.toml"
    );
    eprintln!("rust-version {declared}; highest dependency: {by} {needed}");
}
