//! FrameAccumulator fed a byte stream in chunks whose sizes come from the
//! input: never panics, never yields an empty, oversized or 0x00-containing
//! frame, and every yielded frame goes through both decoders.
#![no_main]
use libfuzzer_sys::fuzz_target;
use navi_protocol::link::{
    decode_frame, FeedEvent, FrameAccumulator, HostToMaster, MasterToHost, MAX_LINK_FRAME,
};

fuzz_target!(|data: &[u8]| {
    let Some((&chunk, stream)) = data.split_first() else {
        return;
    };
    let chunk = usize::from(chunk).max(1);
    let mut acc = FrameAccumulator::<MAX_LINK_FRAME>::new();
    for piece in stream.chunks(chunk) {
        let mut rest = piece;
        while !rest.is_empty() {
            let (used, event) = acc.feed(rest);
            assert!(used >= 1 && used <= rest.len());
            rest = &rest[used..];
            if let FeedEvent::Frame(frame) = event {
                assert!(!frame.is_empty() && frame.len() <= MAX_LINK_FRAME && !frame.contains(&0));
                let mut copy = frame.to_vec();
                let _ = decode_frame::<HostToMaster>(frame);
                let _ = decode_frame::<MasterToHost>(&mut copy);
            }
        }
    }
});
