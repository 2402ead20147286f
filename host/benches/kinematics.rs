//! Benchmarks of the kinematics (issues 6 and 17): FK, Jacobians, the
//! calibrated IK and calibration, over varied inputs.
//!
//! Besides criterion's estimates (means of batches), the `ik_per_call`
//! report times every single call of `solve` / `solve_best` over 10 000
//! random poses and prints the per-call distribution (median, p99, p99.9,
//! max) and how many converged to 1e-6 mm: a tail hides in batch means.
//! Issue 17's goals: `solve` median <= 5 us, p99.9 <= 20 us, 10 000 of
//! 10 000 converged; `solve_best` median <= 3 us; calibration (the arm's 36
//! from 180 full poses, and the needle end-effector's 6 from 180 tip
//! positions or full poses) <= 20 ms. On a shared machine criterion's batch
//! means include preemption; the per-call minimum of 3 passes does not.
//!
//! `cargo bench -p navi --bench kinematics -- --quick`
//! (only the per-call report: `... -- ik_per_call`)

use criterion::{black_box, criterion_group, criterion_main, BatchSize, Criterion};
use navi::kinematics::calibration::{calibrate, CalibrationOptions, Measurement};
use navi::kinematics::dataset::{generate, random_params, DatasetSpec, SplitMix64};
use navi::kinematics::ik::{self, IkOptions};
use navi::kinematics::needle::{calibrate_needle, needle_in_base};
use navi::kinematics::{ErrorParams, JointLimits, JointVector, NaviModel, NeedleParams, Pose};
use std::time::Instant;

fn calibrated_model() -> NaviModel {
    let mut rng = SplitMix64::new(7);
    NaviModel::new(&random_params(&mut rng, 0.5, 0.2f64.to_radians()))
}

/// Random joint vectors within 97 % of the limits.
fn random_qs(n: usize, seed: u64) -> Vec<JointVector> {
    let limits = JointLimits::default();
    let mut rng = SplitMix64::new(seed);
    (0..n)
        .map(|_| {
            let mut q = [0.0; 6];
            for (i, v) in q.iter_mut().enumerate() {
                let (lo, hi) = (limits.lower_rad[i] * 0.97, limits.upper_rad[i] * 0.97);
                *v = lo + (hi - lo) * rng.uniform();
            }
            JointVector(q)
        })
        .collect()
}

/// Random reachable poses (FK of random joints within the limits).
fn random_poses(model: &NaviModel, n: usize, seed: u64) -> Vec<Pose> {
    random_qs(n, seed)
        .iter()
        .filter_map(|q| model.tool_in_base(q).ok())
        .collect()
}

/// Per-call distribution of `ns` (sorted in place), us.
fn distribution(ns: &mut [u64]) -> String {
    ns.sort_unstable();
    let at = |p: f64| ns[((ns.len() as f64 * p) as usize).min(ns.len() - 1)] as f64 / 1000.0;
    let mean = ns.iter().sum::<u64>() as f64 / ns.len() as f64 / 1000.0;
    format!(
        "median {:6.2} us  mean {:6.2}  p99 {:6.2}  p99.9 {:6.2}  max {:7.2}",
        at(0.5),
        mean,
        at(0.99),
        at(0.999),
        ns[ns.len() - 1] as f64 / 1000.0
    )
}

/// Converged: some solution within this of the pose (issue 17's criterion).
const CONVERGED_MM: f64 = 1e-6;

/// Passes over the inputs; each call's time is its fastest pass, so a
/// preemption by another process on a shared machine does not land in the
/// tail (the first pass alone is printed too).
const PASSES: usize = 3;

/// Times `f` on every input, `PASSES` times; returns (first pass, per-input
/// minimum) in ns.
fn per_call<T, R>(inputs: &[T], mut f: impl FnMut(&T) -> R) -> (Vec<u64>, Vec<u64>) {
    let mut best = vec![u64::MAX; inputs.len()];
    let mut first = Vec::with_capacity(inputs.len());
    for pass in 0..PASSES {
        for (b, x) in best.iter_mut().zip(inputs) {
            let t = Instant::now();
            black_box(f(black_box(x)));
            let ns = t.elapsed().as_nanos() as u64;
            if pass == 0 {
                first.push(ns);
            }
            *b = (*b).min(ns);
        }
    }
    (first, best)
}

fn report(name: &str, (mut first, mut best): (Vec<u64>, Vec<u64>), extra: &str) {
    println!(
        "per_call {name:<11} n={}  min of {PASSES}: {}{extra}",
        best.len(),
        distribution(&mut best)
    );
    println!(
        "per_call {name:<11} n={}  one pass:  {}",
        first.len(),
        distribution(&mut first)
    );
}

fn ik_per_call(c: &mut Criterion) {
    let _ = c;
    let model = calibrated_model();
    let limits = JointLimits::default();
    let opts = IkOptions::default();
    let poses = random_poses(&model, 10_000, 99);
    let n = poses.len();
    let mut converged = 0;
    let mut iterations = 0usize;
    for p in &poses {
        if let Ok(s) = ik::solve(&model, p, &limits, &opts) {
            iterations += s.iter().map(|s| s.iterations).sum::<usize>();
            if s.iter().any(|s| s.position_error_mm <= CONVERGED_MM) {
                converged += 1;
            }
        }
    }
    let t = per_call(&poses, |p| ik::solve(&model, p, &limits, &opts));
    report(
        "solve",
        t,
        &format!(
            "  converged {converged}/{n} ({:.1} LM iterations/pose)",
            iterations as f64 / n as f64
        ),
    );
    let converged = poses
        .iter()
        .filter(|p| {
            ik::solve_best(&model, p, &limits, &opts)
                .is_ok_and(|s| s.position_error_mm <= CONVERGED_MM)
        })
        .count();
    let t = per_call(&poses, |p| ik::solve_best(&model, p, &limits, &opts));
    report("solve_best", t, &format!("  converged {converged}/{n}"));
    let qs = random_qs(10_000, 5);
    report("fk", per_call(&qs, |q| model.tool_in_base(q)), "");
    report("jacobian", per_call(&qs, |q| model.jacobian(q)), "");
}

fn kinematics(c: &mut Criterion) {
    let model = calibrated_model();
    // Varied joint angles: a constant q reads about 22 % low (issue 17).
    let qs = random_qs(1024, 5);
    let mut i = 0;
    c.bench_function("fk_calibrated", |b| {
        b.iter(|| {
            i = (i + 1) % qs.len();
            black_box(&model).tool_in_base(black_box(&qs[i]))
        })
    });
    c.bench_function("geometric_jacobian", |b| {
        b.iter(|| {
            i = (i + 1) % qs.len();
            black_box(&model).jacobian(black_box(&qs[i]))
        })
    });
    c.bench_function("identification_jacobian_6x36", |b| {
        b.iter(|| {
            i = (i + 1) % qs.len();
            black_box(&model).identification_jacobian(black_box(&qs[i]))
        })
    });
    c.bench_function("model_from_params", |b| {
        b.iter(|| NaviModel::new(black_box(model.params())))
    });

    let poses = random_poses(&model, 256, 99);
    let limits = JointLimits::default();
    let opts = IkOptions::default();
    let mut i = 0;
    c.bench_function("ik_calibrated_all_branches", |b| {
        b.iter(|| {
            i = (i + 1) % poses.len();
            ik::solve(&model, black_box(&poses[i]), &limits, &opts)
        })
    });
    let mut j = 0;
    c.bench_function("ik_calibrated_best_branch", |b| {
        b.iter(|| {
            j = (j + 1) % poses.len();
            ik::solve_best(&model, black_box(&poses[j]), &limits, &opts)
        })
    });
    let mut k = 0;
    c.bench_function("ik_closed_form_nominal", |b| {
        b.iter(|| {
            k = (k + 1) % poses.len();
            ik::closed_form_nominal(black_box(&poses[k]), model.geometry(), &limits)
        })
    });
}

fn calibration(c: &mut Criterion) {
    let d = generate(&DatasetSpec::default(), &JointLimits::default());
    let mut group = c.benchmark_group("calibration");
    group.sample_size(10);
    group.bench_function("36_params_180_full_poses", |b| {
        b.iter_batched(
            || d.measurements.clone(),
            |m| calibrate(&m, &ErrorParams::NOMINAL, &CalibrationOptions::default()),
            BatchSize::LargeInput,
        )
    });
    // The needle end-effector's six with the arm fixed (issue 17: at most
    // 20 ms for 180 poses): tip positions, and full poses.
    let arm = calibrated_model();
    let needle = NeedleParams([0.8, -1.1, 0.6, 0.009, -0.007, 0.012]);
    let needle_data = |full: bool| -> Vec<Measurement> {
        random_qs(180, 21)
            .iter()
            .filter_map(|q| {
                let p = needle_in_base(&arm, &needle, q).ok()?;
                Some(Measurement {
                    q_rad: *q,
                    position_mm: p.translation_mm,
                    rotation: full.then_some(p.rotation),
                })
            })
            .collect()
    };
    for (name, full) in [
        ("needle_6_params_180_positions", false),
        ("needle_6_params_180_full_poses", true),
    ] {
        let m = needle_data(full);
        group.bench_function(name, |b| {
            b.iter(|| {
                calibrate_needle(
                    &arm,
                    black_box(&m),
                    &NeedleParams::NOMINAL,
                    &CalibrationOptions::default(),
                )
            })
        });
    }
    group.finish();
}

criterion_group!(benches, ik_per_call, kinematics, calibration);
criterion_main!(benches);
