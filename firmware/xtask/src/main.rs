//! Build tasks, run as `cargo xtask <task>` (alias in `.cargo/config.toml`):
//! - `size`: build the board images, report flash/RAM, fail over budget;
//! - `qemu-test`: run the joint core's on-target test under QEMU.

mod qemu;
mod size;

fn main() {
    let task = std::env::args().nth(1);
    let result = match task.as_deref() {
        Some("qemu-test") => qemu::qemu_test(),
        Some("size") => size::run(),
        _ => Err("usage: cargo xtask <size|qemu-test>".to_string()),
    };
    if let Err(e) = result {
        eprintln!("xtask: {e}");
        std::process::exit(1);
    }
}
