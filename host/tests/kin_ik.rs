//! Inverse kinematics: closed-form branches, calibrated refinement, round
//! trips with random joints and parameters, convergence rate, refusals.

use navi::kinematics::dataset::{random_params, SplitMix64};
use navi::kinematics::ik::{self, IkError, IkOptions};
use navi::kinematics::{ErrorParams, JointLimits, JointVector, NaviModel, Pose, NAVI_GEOMETRY};
use proptest::prelude::*;

fn random_q(rng: &mut SplitMix64, limits: &JointLimits) -> JointVector {
    let mut q = [0.0; 6];
    for (i, v) in q.iter_mut().enumerate() {
        // Stay a little inside the limits so the round trip is not refused.
        let (lo, hi) = (limits.lower_rad[i] * 0.97, limits.upper_rad[i] * 0.97);
        *v = lo + (hi - lo) * rng.uniform();
    }
    JointVector(q)
}

fn contains(solutions: &[ik::IkSolution], q: &JointVector, tol: f64) -> bool {
    solutions.iter().any(|s| {
        s.q_rad
            .0
            .iter()
            .zip(q.0.iter())
            .all(|(a, b)| navi::kinematics::types::wrap_angle_rad(a - b).abs() < tol)
    })
}

#[test]
fn closed_form_returns_every_branch_and_each_reaches_the_pose() {
    let model = NaviModel::nominal();
    let limits = JointLimits::default();
    let q = JointVector([0.3, 0.8, -1.1, 0.4, 1.3, -0.6]);
    let tool_in_base = model.tool_in_base(&q).unwrap();
    let branches = ik::closed_form_nominal(&tool_in_base, &NAVI_GEOMETRY, &limits);
    // q1 has one branch inside +-60 deg, then 2 elbows x 2 wrists.
    assert_eq!(branches.len(), 4, "{branches:?}");
    assert!(contains(
        &branches
            .iter()
            .map(|q| ik::IkSolution {
                q_rad: *q,
                position_error_mm: 0.0,
                rotation_error_rad: 0.0,
                iterations: 0
            })
            .collect::<Vec<_>>(),
        &q,
        1e-9
    ));
    for b in &branches {
        let (dp, dr) = model.tool_in_base(b).unwrap().error_to(&tool_in_base);
        assert!(dp < 1e-9 && dr < 1e-12, "branch {b:?}: {dp} mm {dr} rad");
    }
}

#[test]
fn tighter_limits_drop_branches() {
    let model = NaviModel::nominal();
    let q = JointVector([0.3, 0.8, -1.1, 0.4, 1.3, -0.6]);
    let tool_in_base = model.tool_in_base(&q).unwrap();
    let mut limits = JointLimits::default();
    // Elbow only negative.
    limits.upper_rad[2] = 0.0;
    let all = ik::solve(&model, &tool_in_base, &limits, &IkOptions::default()).unwrap();
    assert_eq!(all.len(), 2);
    assert!(all.iter().all(|s| s.q_rad.0[2] <= 0.0));
}

#[test]
fn unreachable_pose_reports_the_residual() {
    let model = NaviModel::nominal();
    let far = Pose::new(
        model.tool_in_base(&JointVector::ZERO).unwrap().rotation,
        nalgebra::Vector3::new(3000.0, 0.0, 0.0),
    );
    match ik::solve(&model, &far, &JointLimits::default(), &IkOptions::default()) {
        Err(IkError::Unreachable {
            position_error_mm, ..
        }) => {
            assert!(position_error_mm > 100.0, "{position_error_mm}")
        }
        other => panic!("expected Unreachable, got {other:?}"),
    }
}

#[test]
fn pose_beyond_joint_limits_is_refused_with_the_joint() {
    let model = NaviModel::nominal();
    let mut limits = JointLimits::default();
    // q = 0 lies inside; allow q1 only above 0.2 rad.
    limits.lower_rad[0] = 0.2;
    let tool_in_base = model.tool_in_base(&JointVector::ZERO).unwrap();
    match ik::solve(&model, &tool_in_base, &limits, &IkOptions::default()) {
        Err(IkError::OutsideJointLimits { joint, .. }) => assert_eq!(joint, 1),
        other => panic!("expected OutsideJointLimits, got {other:?}"),
    }
}

#[test]
fn calibrated_ik_converges_below_one_micrometre_on_999_permille() {
    let limits = JointLimits::default();
    let opts = IkOptions::default();
    let mut rng = SplitMix64::new(0x005e_ed1c);
    let trials = 10_000;
    let mut failures = 0;
    let mut checked = 0;
    for _ in 0..trials {
        // A new calibrated robot for every pose.
        let params = random_params(&mut rng, 0.5, 0.2f64.to_radians());
        let model = NaviModel::new(&params);
        let q = random_q(&mut rng, &limits);
        let Ok(tool_in_base) = model.tool_in_base(&q) else {
            continue;
        };
        checked += 1;
        match ik::solve(&model, &tool_in_base, &limits, &opts) {
            Ok(s) => {
                let best = s
                    .iter()
                    .map(|s| s.position_error_mm)
                    .fold(f64::INFINITY, f64::min);
                // Verify independently with the FK.
                let ok = s.iter().any(|s| {
                    let (dp, dr) = model
                        .tool_in_base(&s.q_rad)
                        .unwrap()
                        .error_to(&tool_in_base);
                    dp < 1e-3 && dr < 1e-6
                });
                if !ok || best >= 1e-3 {
                    failures += 1;
                    eprintln!("not converged: q {q:?} best {best}");
                }
            }
            Err(e) => {
                failures += 1;
                eprintln!("failed: q {q:?}: {e}");
            }
        }
    }
    let rate = 1.0 - failures as f64 / checked as f64;
    eprintln!("converged on {checked} - {failures} of {checked} reachable random poses");
    assert!(checked > 9900);
    assert!(
        rate >= 0.999,
        "converged on {:.4} of {checked} poses ({failures} failures)",
        rate
    );
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(200))]
    #[test]
    fn fk_ik_round_trip_finds_the_original_configuration(
        seed in any::<u64>(),
    ) {
        let limits = JointLimits::default();
        let mut rng = SplitMix64::new(seed);
        let params = random_params(&mut rng, 0.5, 0.2f64.to_radians());
        let model = NaviModel::new(&params);
        let q = random_q(&mut rng, &limits);
        let tool_in_base = model.tool_in_base(&q).unwrap();
        let s = ik::solve(&model, &tool_in_base, &limits, &IkOptions::default()).unwrap();
        for sol in &s {
            prop_assert!(sol.position_error_mm < 1e-3 && sol.rotation_error_rad < 1e-6);
            prop_assert!(limits.violation(&sol.q_rad).is_none());
        }
        // Away from the wrist singularity (q5 = +-pi/2) and the stretched
        // elbow (q3 = 0) the original branch is among them. Near the elbow
        // the problem is ill-conditioned: seed 9696488867679273346 (q3 =
        // 0.0012 rad) gave two solutions 1.2e-5 rad either side of the
        // original, both within 7e-8 mm, which is right, not a miss.
        if (q.0[4].abs() - std::f64::consts::FRAC_PI_2).abs() > 0.05 && q.0[2].abs() > 0.01 {
            prop_assert!(contains(&s, &q, 1e-5), "seed {seed}: q {:?} not in {:?}", q, s);
        }
    }
}

#[test]
fn nominal_params_and_default_are_the_same_model() {
    assert_eq!(
        NaviModel::new(&ErrorParams::default()),
        NaviModel::nominal()
    );
}

#[test]
fn singular_configurations_still_converge_on_calibrated_models() {
    let limits = JointLimits::default();
    let opts = IkOptions::default();
    let half_pi = std::f64::consts::FRAC_PI_2;
    let configurations = [
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],        // straight elbow
        [0.2, 0.5, -0.7, 0.3, half_pi, 0.4],   // wrist singular (b = 0)
        [-0.3, 0.5, 0.0, 1.0, -half_pi, -0.4], // straight elbow and wrist singular
        [0.9, -1.0, 0.01, 0.0, 1.2, 3.0],      // crank near its limit
    ];
    let mut rng = SplitMix64::new(17);
    for q in configurations {
        for _ in 0..200 {
            let model = NaviModel::new(&random_params(&mut rng, 0.5, 0.2f64.to_radians()));
            let q = JointVector(q);
            let tool_in_base = model.tool_in_base(&q).unwrap();
            let s = ik::solve(&model, &tool_in_base, &limits, &opts)
                .unwrap_or_else(|e| panic!("q {q:?}: {e}"));
            assert!(s.iter().all(|s| s.position_error_mm < 1e-3));
        }
    }
}

#[test]
fn solve_best_returns_one_of_the_solutions_nearly_always_the_best_ranked() {
    // solve_best refines seeds in order of limit margin and stops at the
    // first accepted one (issue 17): it must still be a solution `solve`
    // finds, usually the one `solve` ranks first, else one of nearly the
    // same margin (measured: 81 % the same, margin at most 0.066 lower).
    let limits = JointLimits::default();
    let opts = IkOptions::default();
    let mut rng = SplitMix64::new(17);
    let model = NaviModel::new(&random_params(&mut rng, 0.5, 0.2f64.to_radians()));
    let (mut same, mut total) = (0, 0);
    for _ in 0..500 {
        let q = random_q(&mut rng, &limits);
        let Ok(tool_in_base) = model.tool_in_base(&q) else {
            continue;
        };
        let all = ik::solve(&model, &tool_in_base, &limits, &opts).unwrap();
        let best = ik::solve_best(&model, &tool_in_base, &limits, &opts).unwrap();
        assert!(best.position_error_mm <= opts.accept_position_mm);
        assert!(contains(&all, &best.q_rad, 1e-6), "{best:?} not in {all:?}");
        assert_eq!(limits.violation(&best.q_rad), None);
        total += 1;
        if contains(&all[..1], &best.q_rad, 1e-6) {
            same += 1;
        }
        // Seeds are ranked before refinement, so a solution whose margin is
        // close to the best one may come first; never a much worse one.
        let (mb, m0) = (limits.margin(&best.q_rad), limits.margin(&all[0].q_rad));
        assert!(mb >= m0 - 0.1, "margin {mb} against {m0}");
    }
    assert!(same * 100 >= total * 75, "{same} of {total}");
}

#[test]
fn solutions_are_inside_the_joints_count_limits() {
    // q4 and q6 stop at +-179 deg (the encoder wraps at +-180): no solution
    // is returned outside the count limits; one near the limit is kept.
    let limits = JointLimits::from_arm_config(&navi::arm_config::ArmConfig::default());
    let model = NaviModel::nominal();
    let deg = std::f64::consts::PI / 180.0;
    for q in [
        JointVector([0.1, -0.5, 0.9, 178.0 * deg, 0.3, 0.2]),
        JointVector([0.1, -0.5, 0.9, 0.4, -0.7, -178.0 * deg]),
    ] {
        let tool_in_base = model.tool_in_base(&q).unwrap();
        let all = ik::solve(&model, &tool_in_base, &limits, &IkOptions::default()).unwrap();
        for s in &all {
            assert_eq!(limits.violation_beyond(&s.q_rad, 0.0), None, "{s:?}");
        }
        assert!(contains(&all, &q, 1e-6), "{all:?}");
    }
    // At +pi (the wrap) the pose has no solution inside the limits on that
    // branch: whatever is returned is inside them.
    let q = JointVector([0.1, -0.5, 0.9, 0.4, -0.7, std::f64::consts::PI]);
    let tool_in_base = model.tool_in_base(&q).unwrap();
    if let Ok(all) = ik::solve(&model, &tool_in_base, &limits, &IkOptions::default()) {
        for s in &all {
            assert_eq!(limits.violation_beyond(&s.q_rad, 0.0), None, "{s:?}");
        }
    }
}
