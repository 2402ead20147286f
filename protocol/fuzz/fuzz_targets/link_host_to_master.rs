//! decode_frame::<HostToMaster> on one frame (bytes between delimiters).
//! Never panics; whatever decodes re-encodes to the input.
#![no_main]
use libfuzzer_sys::fuzz_target;
use navi_protocol::link::{decode_frame, encode_frame, HostToMaster, MAX_LINK_FRAME};

fuzz_target!(|data: &[u8]| {
    let mut frame = data.to_vec();
    if let Ok((header, msg)) = decode_frame::<HostToMaster>(&mut frame) {
        let mut out = [0u8; MAX_LINK_FRAME];
        let n = encode_frame(&header, &msg, &mut out).expect("a decoded message re-encodes");
        // COBS has one canonical encoding per payload, so this is exact.
        assert_eq!(&out[..n - 1], data);
    }
});
