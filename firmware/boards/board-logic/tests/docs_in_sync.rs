//! The README repeats tables whose source of truth is code: the joint and
//! master pin maps (`joint-board/src/pins.rs`, `master-board/src/pins.rs`)
//! and the master's USB identity
//! (`protocol/src/usb.rs`, the definition the host's auto-detect shares, plus
//! the serial string in `master-board/src/usb_id.rs`). These tests fail when
//! they drift.

const README: &str = include_str!("../../README.md");
const PINS_RS: &str = include_str!("../../joint-board/src/pins.rs");
const MASTER_PINS_RS: &str = include_str!("../../master-board/src/pins.rs");
const USB_ID_RS: &str = include_str!("../../master-board/src/usb_id.rs");
const PROTOCOL_USB_RS: &str = include_str!("../../../../protocol/src/usb.rs");

fn assert_table_in_readme(source: &str, name: &str, min_rows: usize) {
    let rows: Vec<&str> = source
        .lines()
        .filter_map(|l| l.strip_prefix("//! "))
        .filter(|l| l.starts_with('|'))
        .collect();
    assert!(rows.len() >= min_rows, "pin table not found in {name}");
    for row in rows {
        assert!(
            README.lines().any(|l| l == row),
            "README.md lacks the {name} row:\n{row}"
        );
    }
}

#[test]
fn readme_pin_map_matches_pins_rs() {
    assert_table_in_readme(PINS_RS, "joint-board/src/pins.rs", 11);
}

#[test]
fn readme_master_pin_map_matches_master_pins_rs() {
    assert_table_in_readme(MASTER_PINS_RS, "master-board/src/pins.rs", 7);
}

#[test]
fn readme_usb_identity_matches_usb_id_rs() {
    let mut checked = 0;
    let literal = |l: &&str| !l.contains("usb::");
    for line in PROTOCOL_USB_RS
        .lines()
        .filter(|l| l.starts_with("pub const MASTER_"))
        .chain(
            USB_ID_RS
                .lines()
                .filter(|l| l.starts_with("pub const USB_"))
                .filter(literal),
        )
    {
        let Some((_, value)) = line.split_once(" = ") else {
            continue;
        };
        let value = value.trim_end_matches(';').trim_matches('"');
        assert!(
            README.contains(&format!("`{value}`")),
            "README.md lacks `{value}` from usb.rs / usb_id.rs"
        );
        checked += 1;
    }
    assert_eq!(
        checked, 5,
        "expected VID, PID, manufacturer, product, serial"
    );
}
