// Shared by the board build scripts through `include!`: puts memory.x (one
// copy, in firmware/boards/) on the linker search path and passes the
// linker scripts, so a build started with --manifest-path from another
// directory (where .cargo/config.toml is not read) still links.
fn link_setup() {
    let out = std::path::PathBuf::from(std::env::var_os("OUT_DIR").unwrap_or_default());
    let manifest_dir =
        std::path::PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").unwrap_or_default());
    let memory_x = manifest_dir.join("../memory.x");
    if let Err(e) = std::fs::copy(&memory_x, out.join("memory.x")) {
        panic!("cannot copy {}: {e}", memory_x.display());
    }
    println!("cargo:rustc-link-search={}", out.display());
    println!("cargo:rerun-if-changed={}", memory_x.display());
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rustc-link-arg-bins=--nmagic");
    println!("cargo:rustc-link-arg-bins=-Tlink.x");
    println!("cargo:rustc-link-arg-bins=-Tdefmt.x");
}
