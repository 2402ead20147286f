//! JointCommand::decode: first byte is the address, the rest the frame.
//! Never panics; whatever decodes re-encodes to the input.
#![no_main]
use libfuzzer_sys::fuzz_target;
use navi_protocol::i2c::JointCommand;

fuzz_target!(|data: &[u8]| {
    let Some((&addr, frame)) = data.split_first() else {
        return;
    };
    if let Ok(cmd) = JointCommand::decode(addr, frame) {
        assert_eq!(cmd.encode(addr).as_slice(), frame);
    }
});
