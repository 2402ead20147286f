//! UR5 closed-form IK benchmark (issue 15's goal: at most 2 us per pose for
//! all eight branches). Criterion gives batch estimates; `ik_per_call`
//! times every single call over 10 000 varied poses (random joints in
//! +-pi, so near-singular and boundary poses are included) and prints the
//! per-call distribution: median, p99, p99.9, max. Each call's time is its
//! fastest of 5 passes, so a preemption by another process on a shared
//! machine does not land in the tail (the first pass alone is printed too).
//!
//! `cargo bench -p navi-ur5 --bench ik -- --quick`

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use navi_ur5::kinematics::{self, Pose};
use std::time::Instant;

fn poses(n: usize) -> Vec<Pose> {
    let mut seed = 12345u64;
    let mut next = || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((seed >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0) * std::f64::consts::PI
    };
    (0..n)
        .map(|_| kinematics::flange_in_base(&core::array::from_fn(|_| next())))
        .collect()
}

fn distribution(ns: &mut [u64]) -> String {
    ns.sort_unstable();
    let at = |p: f64| ns[((ns.len() as f64 * p) as usize).min(ns.len() - 1)] as f64 / 1000.0;
    format!(
        "median {:5.3} us  p99 {:5.3}  p99.9 {:5.3}  max {:6.3}",
        at(0.5),
        at(0.99),
        at(0.999),
        ns[ns.len() - 1] as f64 / 1000.0
    )
}

fn ik_per_call(_c: &mut Criterion) {
    let ps = poses(10_000);
    let mut best = vec![u64::MAX; ps.len()];
    let mut first = Vec::new();
    for pass in 0..5 {
        for (i, p) in ps.iter().enumerate() {
            let t = Instant::now();
            let _ = black_box(kinematics::inverse(black_box(p), 0.0));
            let ns = t.elapsed().as_nanos() as u64;
            best[i] = best[i].min(ns);
            if pass == 0 {
                first.push(ns);
            }
        }
    }
    let solved: usize = ps
        .iter()
        .map(|p| {
            kinematics::inverse(p, 0.0)
                .iter()
                .filter(|r| r.is_ok())
                .count()
        })
        .sum();
    println!("ik_per_call (all 8 branches, 10 000 poses, {solved} solutions):");
    println!("  best of 5 passes: {}", distribution(&mut best));
    println!("  first pass:       {}", distribution(&mut first));
}

fn criterion_benches(c: &mut Criterion) {
    let ps = poses(1000);
    let mut i = 0;
    c.bench_function("ur5_ik_all_branches", |b| {
        b.iter(|| {
            i = (i + 1) % ps.len();
            kinematics::inverse(black_box(&ps[i]), 0.0)
        })
    });
    let q = [0.3, -1.1, 1.4, -0.6, 0.9, 0.2];
    c.bench_function("ur5_fk", |b| {
        b.iter(|| kinematics::flange_in_base(black_box(&q)))
    });
    c.bench_function("ur5_jacobian", |b| {
        b.iter(|| kinematics::jacobian(black_box(&q)))
    });
}

criterion_group!(benches, ik_per_call, criterion_benches);
criterion_main!(benches);
