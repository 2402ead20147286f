//! Per-frame cost of the tracker (`Tracker::process`) on rendered 256x256
//! and 360x600 sequences (the sizes of the thesis's Table 4.2: 39 ms and
//! 86 ms there). Criterion measures the steady state (tracking with the
//! crop, the next frame of the sequence each iteration); a second pass
//! times every call over the whole sequence (first-frame full search and
//! dropout re-acquisitions included) and prints median, p99 and max.

use criterion::{criterion_group, criterion_main, Criterion};
use navi_us::render::{render_sequence, RenderParams};
use navi_us::{Tracker, TrackerParams};
use std::time::Instant;

fn sizes() -> [(usize, usize); 2] {
    [(256, 256), (360, 600)]
}

fn bench(c: &mut Criterion) {
    for (w, h) in sizes() {
        let p = RenderParams {
            width: w,
            height: h,
            frames: 100,
            seed: 7,
            ..RenderParams::default()
        };
        let (frames, truth) = render_sequence(&p).expect("render");
        let params = TrackerParams::from_mm(0.875 * p.radius_mm, 1.125 * p.radius_mm, p.pixel_mm)
            .expect("params");
        // Per-call distribution over the sequence, 5 passes.
        let mut times_ms = Vec::new();
        let mut detected = 0;
        for _ in 0..5 {
            let mut t = Tracker::new(params).unwrap();
            for (img, f) in frames.iter().zip(&truth.frames) {
                let start = Instant::now();
                let r = t.process(img, f.t_s);
                times_ms.push(start.elapsed().as_secs_f64() * 1e3);
                detected += usize::from(r.detection.is_some());
            }
        }
        let mut sorted = times_ms.clone();
        sorted.sort_by(f64::total_cmp);
        let q = |f: f64| sorted[((sorted.len() - 1) as f64 * f).round() as usize];
        println!(
            "per-call {w}x{h}: median {:.3} ms, p99 {:.3} ms, max {:.3} ms over {} calls ({} detections)",
            q(0.5),
            q(0.99),
            q(1.0),
            sorted.len(),
            detected
        );
        // Full-image search alone (the first frame, re-acquisition).
        let mut k = 0usize;
        c.bench_function(&format!("search_full_{w}x{h}"), |b| {
            b.iter(|| {
                let mut t = Tracker::new(params).unwrap();
                k = (k + 1) % frames.len();
                t.process(&frames[k], 0.0)
            })
        });
        let mut t = Tracker::new(params).unwrap();
        let mut k = 0usize;
        c.bench_function(&format!("track_{w}x{h}"), |b| {
            b.iter(|| {
                k += 1;
                let i = k % frames.len();
                if i == 0 {
                    t.reset();
                }
                t.process(&frames[i], k as f64 * p.frame_period_s)
            })
        });
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(3));
    targets = bench
}
criterion_main!(benches);
