include!("../common/build_link.rs");

/// Joints on one chain (the arm has six).
const JOINT_COUNT: u8 = 6;

fn main() {
    link_setup();
    // The joint's position in the chain, chosen at build time:
    // `NAVI_JOINT_INDEX=3 cargo run --release -p joint-board`.
    println!("cargo:rerun-if-env-changed=NAVI_JOINT_INDEX");
    let raw = std::env::var("NAVI_JOINT_INDEX").unwrap_or_else(|_| "0".into());
    let index: u8 = match raw.trim().parse() {
        Ok(i) if i < JOINT_COUNT => i,
        _ => panic!(
            "NAVI_JOINT_INDEX={raw:?}: expected an integer 0..={} (the joint's position in the chain)",
            JOINT_COUNT - 1
        ),
    };
    println!("cargo:rustc-env=NAVI_JOINT_INDEX={index}");
}
