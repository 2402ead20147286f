//! Criterion benchmarks of issue 6's performance targets: FK <= 0.5 us,
//! Jacobian <= 2 us, calibrated IK median <= 50 us, calibration of 36
//! parameters from 180 poses <= 200 ms.
//!
//! `cargo bench -p navi --bench kinematics -- --quick`

use criterion::{black_box, criterion_group, criterion_main, BatchSize, Criterion};
use navi::kinematics::calibration::{calibrate, CalibrationOptions};
use navi::kinematics::dataset::{generate, random_params, DatasetSpec, SplitMix64};
use navi::kinematics::ik::{self, IkOptions};
use navi::kinematics::{ErrorParams, JointLimits, JointVector, NaviModel, Pose};

fn calibrated_model() -> NaviModel {
    let mut rng = SplitMix64::new(7);
    NaviModel::new(&random_params(&mut rng, 0.5, 0.2f64.to_radians()))
}

/// Random reachable poses (FK of random joints within the limits).
fn random_poses(model: &NaviModel, n: usize) -> Vec<Pose> {
    let limits = JointLimits::default();
    let mut rng = SplitMix64::new(99);
    (0..n)
        .filter_map(|_| {
            let mut q = [0.0; 6];
            for (i, v) in q.iter_mut().enumerate() {
                let (lo, hi) = (limits.lower_rad[i] * 0.97, limits.upper_rad[i] * 0.97);
                *v = lo + (hi - lo) * rng.uniform();
            }
            model.tool_in_base(&JointVector(q)).ok()
        })
        .collect()
}

fn kinematics(c: &mut Criterion) {
    let model = calibrated_model();
    let q = JointVector([0.2, 0.4, -0.9, 0.3, 0.7, -0.5]);
    c.bench_function("fk_calibrated", |b| {
        b.iter(|| black_box(&model).tool_in_base(black_box(&q)))
    });
    c.bench_function("geometric_jacobian", |b| {
        b.iter(|| black_box(&model).jacobian(black_box(&q)))
    });
    c.bench_function("identification_jacobian_6x36", |b| {
        b.iter(|| black_box(&model).identification_jacobian(black_box(&q)))
    });
    c.bench_function("model_from_params", |b| {
        b.iter(|| NaviModel::new(black_box(model.params())))
    });

    let poses = random_poses(&model, 256);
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
    let nominal_limits = limits;
    let mut k = 0;
    c.bench_function("ik_closed_form_nominal", |b| {
        b.iter(|| {
            k = (k + 1) % poses.len();
            ik::closed_form_nominal(black_box(&poses[k]), model.geometry(), &nominal_limits)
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
    group.finish();
}

criterion_group!(benches, kinematics, calibration);
criterion_main!(benches);
