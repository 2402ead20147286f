//! The README's joint-limit table is the one in `navi_protocol::limits`:
//! a changed constant without a changed README (or the reverse) fails here.

use navi_protocol::limits::{
    default_angle_limits_counts, DEFAULT_ANGLE_RANGES_DEG, DEFAULT_MAX_ACCEL_COUNTS_PER_S2,
    DEFAULT_MAX_SPEED_COUNTS_PER_S,
};

/// The table rows the README must contain, generated from the constants.
fn expected_rows() -> Vec<String> {
    DEFAULT_ANGLE_RANGES_DEG
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let (min, max) = default_angle_limits_counts(i as u8).expect("joint index");
            format!(
                "| q{} | {} .. {} | {} .. {} |",
                i + 1,
                r.min_deg,
                r.max_deg,
                min,
                max
            )
        })
        .collect()
}

#[test]
fn readme_joint_limits_match_the_protocol_constants() {
    let readme = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/../README.md"))
        .expect("README.md next to the workspace");
    for row in expected_rows() {
        assert!(
            readme.contains(&row),
            "README.md lacks the joint-limit row `{row}` (navi_protocol::limits)"
        );
    }
    let speed = format!("{DEFAULT_MAX_SPEED_COUNTS_PER_S} counts/s");
    let accel = format!("{DEFAULT_MAX_ACCEL_COUNTS_PER_S2} counts/s^2");
    assert!(readme.contains(&speed), "README.md lacks `{speed}`");
    assert!(readme.contains(&accel), "README.md lacks `{accel}`");
}
