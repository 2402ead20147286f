include!("../common/build_link.rs");

fn main() {
    link_setup();
}
