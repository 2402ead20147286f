//! Benchmarks of the CT phantom generator and the skin-marker detector on a
//! typical series (the default phantom: 256 x 256 x 60, 0.8 x 0.8 x 2 mm, four
//! holed 12 mm markers, table, bone, vessel, target board, 15 HU noise).
//!
//! Besides criterion's estimates, `per_call` times 15 single calls of each and
//! prints the median (criterion's figures are means of batches).
//!
//! `cargo bench -p navi-ct --bench markers -- --quick`

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use navi_ct::markers::{find_markers, MarkerParams};
use navi_ct::phantom::{generate, Orientation, PhantomSpec};
use std::time::Instant;

/// Median wall time of `n` single calls, ms.
fn median_ms(n: usize, mut f: impl FnMut()) -> f64 {
    let mut t: Vec<f64> = (0..n)
        .map(|_| {
            let start = Instant::now();
            f();
            start.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[n / 2]
}

fn benches(c: &mut Criterion) {
    let spec = PhantomSpec::default();
    let (volume, truth) = generate(&spec).expect("default phantom");
    let params = MarkerParams::new(spec.marker_diameter_mm);
    let found = find_markers(&volume, &params).expect("search");
    assert_eq!(found.len(), truth.markers.len());
    let mut group = c.benchmark_group("ct");
    group.sample_size(10);
    group.bench_function("find_markers 256x256x60", |b| {
        b.iter(|| find_markers(black_box(&volume), &params).unwrap())
    });
    group.bench_function("phantom generate 256x256x60", |b| {
        b.iter(|| generate(black_box(&spec)).unwrap())
    });
    let oblique = PhantomSpec::for_grid(
        [256, 256, 60],
        [0.8, 0.8, 2.0],
        Orientation::Rotated {
            axis_lps: [1.0, 0.3, 0.0],
            angle_deg: 25.0,
        },
    );
    let (vol_oblique, _) = generate(&oblique).expect("oblique phantom");
    group.bench_function("find_markers 256x256x60 oblique", |b| {
        b.iter(|| find_markers(black_box(&vol_oblique), &params).unwrap())
    });
    group.finish();
    println!(
        "per_call median: find_markers {:.1} ms, oblique {:.1} ms, generate {:.1} ms",
        median_ms(15, || {
            black_box(find_markers(&volume, &params).unwrap());
        }),
        median_ms(15, || {
            black_box(find_markers(&vol_oblique, &params).unwrap());
        }),
        median_ms(15, || {
            black_box(generate(&spec).unwrap());
        }),
    );
}

criterion_group!(ct, benches);
criterion_main!(ct);
