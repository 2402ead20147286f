//! Every method against exact synthetic data (recovers the truth to
//! rounding), against noisy data (the refinement beats the closed forms),
//! and the refusals of degenerate pose sets.

use nalgebra::{Isometry3, Vector3};
use navi_handeye::metrics::truth_error;
use navi_handeye::pivot::{pivot_linear, pivot_refined};
use navi_handeye::sim::{perturb, Rng, Scenario};
use navi_handeye::{calibrate, HandEyeError, Method, NoiseModel, PosePair};

const ALL: [Method; 5] = [
    Method::Separable,
    Method::Simultaneous,
    Method::Refined,
    Method::ParkMartin,
    Method::ParkMartinRefined,
];

#[test]
fn every_method_recovers_exact_data_to_rounding() {
    let s = Scenario::thesis_like();
    for seed in 1..=5 {
        let (_, exact) = s.draw(12, seed);
        for m in ALL {
            let r = calibrate(&exact, m, &NoiseModel::default()).unwrap();
            let e = truth_error(&r.calibration, &s.truth);
            assert!(
                e.base_in_ref_rot_deg < 1e-8
                    && e.tool_in_ee_rot_deg < 1e-8
                    && e.base_in_ref_trans_mm < 1e-8
                    && e.tool_in_ee_trans_mm < 1e-8,
                "{m:?} seed {seed}: {e:?}"
            );
            assert!(
                r.metrics.trans_mm.max < 1e-7 && r.metrics.rot_deg.max < 1e-8,
                "{m:?} seed {seed}: {:?} {:?}",
                r.metrics.rot_deg,
                r.metrics.trans_mm
            );
        }
    }
}

#[test]
fn refinement_beats_the_closed_forms_on_noisy_data() {
    let s = Scenario::thesis_like();
    let mut sum = std::collections::HashMap::new();
    let seeds = 10;
    for seed in 1..=seeds {
        let (noisy, _) = s.draw(30, 100 + seed);
        for m in ALL {
            let r = calibrate(&noisy, m, &s.noise).unwrap();
            let e = truth_error(&r.calibration, &s.truth);
            let acc = sum.entry(m.name()).or_insert([0.0; 4]);
            acc[0] += e.base_in_ref_rot_deg / seeds as f64;
            acc[1] += e.base_in_ref_trans_mm / seeds as f64;
            acc[2] += e.tool_in_ee_rot_deg / seeds as f64;
            acc[3] += e.tool_in_ee_trans_mm / seeds as f64;
        }
    }
    for (k, v) in &sum {
        eprintln!(
            "{k:>14}: base {:.4} deg {:.3} mm, tool {:.4} deg {:.3} mm",
            v[0], v[1], v[2], v[3]
        );
    }
    let refined = sum["refined"];
    for closed in ["separable", "simultaneous", "park"] {
        for k in 0..4 {
            assert!(refined[k] < sum[closed][k], "{closed} component {k}");
        }
    }
    // The two refined starts reach the same minimum.
    let pr = sum["park-refined"];
    for k in 0..4 {
        assert!((pr[k] - refined[k]).abs() < 1e-6 * (1.0 + refined[k]));
    }
}

fn with_ee(poses: &[PosePair], f: impl Fn(usize) -> Isometry3<f64>) -> Vec<PosePair> {
    poses
        .iter()
        .enumerate()
        .map(|(i, p)| PosePair {
            ee_in_base: f(i),
            ..*p
        })
        .collect()
}

#[test]
fn degenerate_pose_sets_are_refused_with_the_reason() {
    let s = Scenario::thesis_like();
    let (noisy, _) = s.draw(10, 3);
    let noise = NoiseModel::default();
    assert!(matches!(
        calibrate(&noisy[..3], Method::Refined, &noise),
        Err(HandEyeError::TooFewPoses { got: 3, min: 4 })
    ));
    // Ten recordings of (nearly) three poses.
    let near = with_ee(&noisy, |i| {
        noisy[i % 3].ee_in_base
            * Isometry3::new(Vector3::new(0.1, 0.0, 0.0), Vector3::new(0.001, 0.0, 0.0))
    });
    let e = calibrate(&near, Method::Separable, &noise).unwrap_err();
    assert!(
        matches!(
            e,
            HandEyeError::NearIdenticalPoses {
                distinct: 3,
                total: 10,
                ..
            }
        ),
        "{e}"
    );
    // Rotations about one axis only (z of the base), positions spread.
    let one_axis = with_ee(&noisy, |i| {
        Isometry3::new(
            Vector3::new(400.0 + 20.0 * i as f64, 10.0 * i as f64, 300.0),
            Vector3::new(0.0, 0.0, 0.3 * i as f64),
        )
    });
    let e = calibrate(&one_axis, Method::Simultaneous, &noise).unwrap_err();
    match e {
        HandEyeError::SingleRotationAxis { axis, .. } => assert!(axis[2].abs() > 0.99, "{axis:?}"),
        other => panic!("{other}"),
    }
    assert!(e_text(&calibrate(&one_axis, Method::Refined, &noise)).contains("other axes"));
    let mut bad = noisy.clone();
    bad[2].tool_in_ref.translation.vector.x = f64::NAN;
    assert!(matches!(
        calibrate(&bad, Method::Refined, &noise),
        Err(HandEyeError::NonFinite { pose: 2 })
    ));
    let zero = NoiseModel {
        tracker_mm: 0.0,
        ..noise
    };
    assert!(matches!(
        calibrate(&noisy, Method::Refined, &zero),
        Err(HandEyeError::BadNoise { .. })
    ));
}

fn e_text<T>(r: &Result<T, HandEyeError>) -> String {
    r.as_ref().err().map(|e| e.to_string()).unwrap_or_default()
}

#[test]
fn pivot_recovers_the_tip_and_refines_under_noise() {
    let tip = Vector3::new(3.0, -2.0, 160.0);
    let pivot = Vector3::new(100.0, 50.0, -1200.0);
    let mut rng = Rng::new(7);
    let mut exact = Vec::new();
    for _ in 0..40 {
        let w = rng.unit3() * rng.range(0.0, 35f64.to_radians());
        let r = nalgebra::UnitQuaternion::from_scaled_axis(w);
        let t = pivot - r * tip;
        exact.push(Isometry3::from_parts(t.into(), r));
    }
    let lin = pivot_linear(&exact).unwrap();
    assert!((Vector3::from(lin.tip_in_tool_mm) - tip).norm() < 1e-9);
    assert!((Vector3::from(lin.pivot_in_ref_mm) - pivot).norm() < 1e-9);
    assert!(lin.rms_mm < 1e-9);
    let noise = NoiseModel::default();
    let (mut e_lin, mut e_ref) = (0.0, 0.0);
    for seed in 0..20 {
        let mut rng = Rng::new(seed);
        let noisy: Vec<_> = exact
            .iter()
            .map(|p| perturb(p, &mut rng, 0.25, 0.1))
            .collect();
        let l = pivot_linear(&noisy).unwrap();
        let r = pivot_refined(&noisy, &noise).unwrap();
        e_lin += (Vector3::from(l.tip_in_tool_mm) - tip).norm();
        e_ref += (Vector3::from(r.tip_in_tool_mm) - tip).norm();
        assert!(r.rms_mm > 0.1 && r.rms_mm < 1.0, "{}", r.rms_mm);
    }
    eprintln!("pivot tip error over 20 seeds: linear {e_lin:.3} mm, refined {e_ref:.3} mm");
    assert!(e_ref <= e_lin * 1.001);
    // Rotation about one axis: the tip's component along it is unknown.
    let one: Vec<_> = (0..10)
        .map(|i| {
            let r = nalgebra::UnitQuaternion::from_scaled_axis(Vector3::z() * (0.1 * i as f64));
            Isometry3::from_parts((pivot - r * tip).into(), r)
        })
        .collect();
    assert!(matches!(
        pivot_linear(&one),
        Err(HandEyeError::SingleRotationAxis { .. })
    ));
}
