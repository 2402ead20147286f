//! GeneralCall::decode: never panics; whatever decodes re-encodes to the input.
#![no_main]
use libfuzzer_sys::fuzz_target;
use navi_protocol::i2c::GeneralCall;

fuzz_target!(|data: &[u8]| {
    if let Ok(call) = GeneralCall::decode(data) {
        assert_eq!(call.encode().as_slice(), data);
    }
});
