//! Generic DH chain against the UR5 closed form (second thesis, Appendix C),
//! and needle targeting (eqs. 69-79).

use nalgebra::Vector3;
use navi::kinematics::dataset::{random_params, SplitMix64};
use navi::kinematics::dh::UR5;
use navi::kinematics::ik::IkOptions;
use navi::kinematics::targeting::{
    joint_move, phi_theta, plan, TargetError, EXECUTE_MIN_TIME_S, EXECUTE_SPEED_RAD_S,
    MIN_PATH_LENGTH_MM,
};
use navi::kinematics::types::rotation_log;
use navi::kinematics::{JointLimits, JointVector, NaviModel};
use proptest::prelude::*;

/// Appendix C.2 as printed, with `a3 c2 c3 - a3 s2 s3` written `a3 c23`
/// (verified term by term against the DH product: the pose terms are right).
fn ur5_closed_form(q: &[f64; 6]) -> ([[f64; 3]; 3], [f64; 3]) {
    let (d1, a2, a3, d4, d5, d6) = (89.16, -425.0, -392.25, 109.15, 94.65, 82.30);
    let (s1, c1) = q[0].sin_cos();
    let (s2, c2) = q[1].sin_cos();
    let (s5, c5) = q[4].sin_cos();
    let (s6, c6) = q[5].sin_cos();
    let (s23, c23) = (q[1] + q[2]).sin_cos();
    let (s234, c234) = (q[1] + q[2] + q[3]).sin_cos();
    let r = [
        [
            c6 * (s1 * s5 + c1 * c5 * c234) - c1 * s6 * s234,
            -s6 * (s1 * s5 + c1 * c5 * c234) - c1 * c6 * s234,
            c5 * s1 - c1 * c234 * s5,
        ],
        [
            -c6 * (c1 * s5 - c5 * c234 * s1) - s1 * s6 * s234,
            s6 * (c1 * s5 - c5 * c234 * s1) - c6 * s1 * s234,
            -c1 * c5 - c234 * s1 * s5,
        ],
        [
            c234 * s6 + c5 * c6 * s234,
            c6 * c234 - c5 * s6 * s234,
            -s5 * s234,
        ],
    ];
    let p = [
        d4 * s1 + d6 * (c5 * s1 - c1 * c234 * s5) + a2 * c1 * c2 + c1 * d5 * s234 + a3 * c1 * c23,
        a2 * c2 * s1 - d6 * (c1 * c5 + c234 * s1 * s5) - c1 * d4 + d5 * s1 * s234 + a3 * s1 * c23,
        // Printed: d5 (c4 c23 - s4 s23) = d5 c234, d6 s5 (c4 s23 + c23 s4) = d6 s5 s234.
        d1 + a2 * s2 + a3 * s23 - d5 * c234 - d6 * s5 * s234,
    ];
    (r, p)
}

proptest! {
    #[test]
    fn dh_chain_matches_the_ur5_closed_form(q in proptest::array::uniform6(-3.1f64..3.1)) {
        let t = UR5.flange_in_base(&JointVector(q));
        let (r, p) = ur5_closed_form(&q);
        for i in 0..3 {
            prop_assert!((t.translation_mm[i] - p[i]).abs() < 1e-9, "p{i}: {} vs {}", t.translation_mm[i], p[i]);
            for (j, rij) in r[i].iter().enumerate() {
                prop_assert!((t.rotation[(i, j)] - rij).abs() < 1e-12, "r{}{}", i + 1, j + 1);
            }
        }
    }

    #[test]
    fn dh_jacobian_matches_finite_differences(q in proptest::array::uniform6(-3.1f64..3.1)) {
        let (t, jac) = UR5.jacobian(&JointVector(q));
        for j in 0..6 {
            let h = 1e-6;
            let (mut a, mut b) = (q, q);
            a[j] += h;
            b[j] -= h;
            let ta = UR5.flange_in_base(&JointVector(a));
            let tb = UR5.flange_in_base(&JointVector(b));
            let dv = (ta.translation_mm - tb.translation_mm) / (2.0 * h);
            let dw = (rotation_log(&(ta.rotation * t.rotation.transpose()))
                - rotation_log(&(tb.rotation * t.rotation.transpose()))) / (2.0 * h);
            for r in 0..3 {
                prop_assert!((jac[(r, j)] - dv[r]).abs() < 1e-4);
                prop_assert!((jac[(r + 3, j)] - dw[r]).abs() < 1e-7);
            }
        }
    }
}

/// Appendix C.3 term by term. The printed j22 has an unbalanced parenthesis
/// (read here with the d6 term inside `-s1(...)`) and j54 is printed twice;
/// otherwise every term agrees with the DH chain's geometric Jacobian.
fn check_ur5_appendix_c_jacobian(q: [f64; 6]) -> Result<(), TestCaseError> {
    let (_, j) = UR5.jacobian(&JointVector(q));
    let (d4, d5, d6, a2, a3) = (109.15, 94.65, 82.30, -425.0, -392.25);
    let (s1, c1) = q[0].sin_cos();
    let (s2, c2) = q[1].sin_cos();
    let (s3, c3) = q[2].sin_cos();
    let (s4, c4) = q[3].sin_cos();
    let (s5, c5) = q[4].sin_cos();
    let (s23, c23) = (q[1] + q[2]).sin_cos();
    let (s234, c234) = (q[1] + q[2] + q[3]).sin_cos();
    let s2345 = (q[1] + q[2] + q[3] + q[4]).sin();
    let printed = [
        (
            "j11",
            0,
            0,
            d6 * (c1 * c5 + c234 * s1 * s5) + d4 * c1
                - a2 * c2 * s1
                - d5 * s234 * s1
                - a3 * c2 * c3 * s1
                + a3 * s1 * s2 * s3,
        ),
        (
            "j12",
            0,
            1,
            -c1 * (d5 * (s23 * s4 - c23 * c4) + a3 * s23 + a2 * s2
                - d6 * s5 * (c23 * s4 + s23 * c4)),
        ),
        ("j13", 0, 2, c1 * (d5 * c234 - a3 * s23 + d6 * s234 * s5)),
        ("j14", 0, 3, c1 * (d5 * c234 + d6 * s234 * s5)),
        (
            "j15",
            0,
            4,
            d6 * c1 * c2 * c5 * s3 * s4 - d6 * s1 * s5
                + d6 * c1 * c3 * c5 * s2 * s4
                + d6 * c1 * c4 * c5 * s2 * s3
                - d6 * c1 * c2 * c3 * c4 * c5,
        ),
        (
            "j21",
            1,
            0,
            d4 * s1 + d6 * (c5 * s1 - c1 * c234 * s5) + a2 * c1 * c2 + c1 * d5 * s234
                - a3 * c1 * s2 * s3
                + a3 * c1 * c2 * c3,
        ),
        (
            "j22",
            1,
            1,
            -s1 * (a2 * s2 + a3 * s23
                - d5 * (c4 * c23 - s4 * s23)
                - d6 * s5 * (c4 * s23 + c23 * s4)),
        ),
        ("j23", 1, 2, s1 * (c234 * d5 - a3 * s23 + d6 * s5 * s234)),
        ("j24", 1, 3, s1 * (c234 * d5 + d6 * s5 * s234)),
        (
            "j25",
            1,
            4,
            c1 * d6 * s5 - c2 * c3 * c4 * c5 * d6 * s1
                + c2 * c5 * d6 * s1 * s3 * s4
                + c3 * c5 * d6 * s1 * s2 * s4
                + c4 * c5 * d6 * s1 * s2 * s3,
        ),
        (
            "j32",
            2,
            1,
            a2 * c2 + a3 * c23 + d5 * s234 + d6 / 2.0 * (c5 * s234 - c234 * s5 - s2345),
        ),
        (
            "j33",
            2,
            2,
            a3 * c23 + d5 * s234 + d6 / 2.0 * (c5 * s234 - c234 * s5 - s2345),
        ),
        (
            "j34",
            2,
            3,
            d5 * s234 + d6 / 2.0 * (c5 * s234 - c234 * s5 - s2345),
        ),
        ("j42", 3, 1, s1),
        ("j43", 3, 2, s1),
        ("j44", 3, 3, s1),
        ("j45", 3, 4, c1 * s234),
        ("j46", 3, 5, c5 * s1 - c1 * c234 * s5),
        ("j52", 4, 1, -c1),
        ("j53", 4, 2, -c1),
        ("j54", 4, 3, -c1),
        ("j55", 4, 4, s1 * s234),
        ("j56", 4, 5, -c1 * c5 - c234 * s1 * s5),
        ("j65", 5, 4, -c234),
        ("j66", 5, 5, -s5 * s234),
    ];
    for (name, r, c, v) in printed {
        prop_assert!(
            (j[(r, c)] - v).abs() < 1e-6,
            "{name}: printed {v} vs DH {}",
            j[(r, c)]
        );
    }
    // Column 1: rotation about the base z axis.
    prop_assert!(j[(2, 0)].abs() < 1e-12 && j[(3, 0)].abs() < 1e-12 && j[(4, 0)].abs() < 1e-12);
    prop_assert!((j[(5, 0)] - 1.0).abs() < 1e-12);
    // Column 6 has no linear part (the flange origin is on the q6 axis).
    prop_assert!(j.fixed_view::<3, 1>(0, 5).norm() < 1e-9);
    Ok(())
}

proptest! {
    #[test]
    fn ur5_appendix_c_jacobian_matches(q in proptest::array::uniform6(-3.1f64..3.1)) {
        check_ur5_appendix_c_jacobian(q)?;
    }
}

fn home_tip_and_axis() -> (Vector3<f64>, Vector3<f64>) {
    let t = NaviModel::nominal()
        .tool_in_base(&JointVector([0.1, 0.5, -0.9, 0.2, 0.3, 0.1]))
        .unwrap();
    (t.translation_mm, t.rotation.column(0).into_owned())
}

#[test]
fn target_places_the_tip_at_entry_with_the_axis_along_the_path() {
    let mut rng = SplitMix64::new(42);
    let model = NaviModel::new(&random_params(&mut rng, 0.5, 0.2f64.to_radians()));
    let (tip, axis) = home_tip_and_axis();
    let entry = tip + Vector3::new(5.0, -20.0, 10.0);
    let target = entry + (axis + Vector3::new(0.1, 0.2, -0.1)).normalize() * 80.0;
    let p = plan(
        &model,
        &entry,
        &target,
        &JointVector::ZERO,
        &JointLimits::default(),
        &IkOptions::default(),
    )
    .unwrap();
    assert!((p.depth_mm - 80.0).abs() < 1e-9);
    assert!(p.entry_error_mm < 1e-3, "{}", p.entry_error_mm);
    assert!(p.target_error_mm < 1e-3, "{}", p.target_error_mm);
    assert!(p.axis_error_deg < 1e-4);
    // The model at q really has the needle there.
    let reached = model.tool_in_base(&p.q_rad).unwrap();
    assert!((reached.translation_mm - entry).norm() < 1e-3);
    assert!(JointLimits::default().violation(&p.q_rad).is_none());
    // Eq. 74.
    let init = model.tool_in_base(&JointVector::ZERO).unwrap();
    assert!((p.translation_mm - (entry - init.translation_mm)).norm() < 1e-9);
}

#[test]
fn free_roll_is_chosen_away_from_the_limits() {
    let model = NaviModel::nominal();
    let limits = JointLimits::default();
    let (tip, axis) = home_tip_and_axis();
    let target = tip + axis * 60.0;
    let p = plan(
        &model,
        &tip,
        &target,
        &JointVector::ZERO,
        &limits,
        &IkOptions::default(),
    )
    .unwrap();
    let chosen = limits.margin(&p.q_rad);
    // No roll on a 5-degree grid does clearly better.
    for i in 0..72 {
        let roll = i as f64 * 5f64.to_radians();
        let pose = navi::kinematics::Pose::new(
            p.needle_in_rcs.rotation * navi::kinematics::types::rot_x(roll),
            tip,
        );
        for q in navi::kinematics::ik::closed_form_nominal(&pose, model.geometry(), &limits) {
            assert!(
                limits.margin(&q) <= chosen + 0.01,
                "roll {roll}: {} > {chosen}",
                limits.margin(&q)
            );
        }
    }
}

#[test]
fn phi_theta_reproduce_the_direction() {
    for d in [
        Vector3::new(1.0, 0.0, 0.0),
        Vector3::new(0.3, -0.5, 0.2),
        Vector3::new(-0.2, 0.1, -0.9),
        Vector3::new(0.0, 0.0, 1.0),
    ] {
        let d = d.normalize();
        let (phi, theta) = phi_theta(&d);
        let r = navi::kinematics::types::rot_x(phi) * navi::kinematics::types::rot_y(theta);
        assert!((r.column(0) - d).norm() < 1e-12, "{d:?}");
    }
}

#[test]
fn short_far_and_bad_paths_are_refused() {
    let model = NaviModel::nominal();
    let limits = JointLimits::default();
    let opts = IkOptions::default();
    let (tip, axis) = home_tip_and_axis();
    match plan(
        &model,
        &tip,
        &(tip + axis * 3.0),
        &JointVector::ZERO,
        &limits,
        &opts,
    ) {
        Err(TargetError::PathTooShort { length_mm, min_mm }) => {
            assert!((length_mm - 3.0).abs() < 1e-9);
            assert_eq!(min_mm, MIN_PATH_LENGTH_MM);
        }
        other => panic!("{other:?}"),
    }
    let far = Vector3::new(4000.0, 0.0, 0.0);
    assert!(matches!(
        plan(
            &model,
            &far,
            &(far + Vector3::new(50.0, 0.0, 0.0)),
            &JointVector::ZERO,
            &limits,
            &opts
        ),
        Err(TargetError::EntryOutOfReach { .. })
    ));
    let nan = Vector3::new(f64::NAN, 0.0, 0.0);
    assert_eq!(
        plan(&model, &nan, &tip, &JointVector::ZERO, &limits, &opts),
        Err(TargetError::NonFinite)
    );
}

#[test]
fn target_beyond_joint_limits_is_refused() {
    let model = NaviModel::nominal();
    let (tip, axis) = home_tip_and_axis();
    let mut limits = JointLimits::default();
    // The entry needs q1 around 0.1 rad; forbid it.
    limits.lower_rad[0] = 0.5;
    let r = plan(
        &model,
        &tip,
        &(tip + axis * 50.0),
        &JointVector::ZERO,
        &limits,
        &IkOptions::default(),
    );
    assert!(
        matches!(
            r,
            Err(TargetError::OutsideJointLimits { joint: 1, .. })
                | Err(TargetError::Unreachable { .. })
        ),
        "{r:?}"
    );
}

/// The limits the joints enforce: the arm configuration's count limits.
fn count_exact_limits() -> JointLimits {
    JointLimits::from_arm_config(&navi::arm_config::ArmConfig::default())
}

#[test]
fn default_limits_are_the_joints_count_limits() {
    let limits = count_exact_limits();
    assert_eq!(JointLimits::NAVI_DEFAULT, limits);
    assert_eq!(JointLimits::default(), limits);
    let rad_per_count = navi::arm_config::RAD_PER_COUNT;
    // q6 stops at +-179 deg (32586 counts), clear of the encoder's wrap
    // at +-pi.
    assert_eq!(limits.upper_rad[5], 32586.0 * rad_per_count);
    assert_eq!(limits.lower_rad[5], -32586.0 * rad_per_count);
    assert!(limits.upper_rad[5] < std::f64::consts::PI - 0.017);
    assert_eq!(limits.upper_rad[0], 10_923.0 * rad_per_count);
}

#[test]
fn a_vertical_needle_needing_q6_at_pi_is_refused_and_a_tilted_one_planned() {
    // Issue 9 #5: a needle straight down forces q6 = +-pi on this geometry,
    // which the planner used to pick and the joint refused. +-pi is the
    // encoder's wrap, outside q6's +-179 deg: the plan is refused naming q6
    // and the numbers, never sent.
    let model = NaviModel::nominal();
    let limits = count_exact_limits();
    let entry = Vector3::new(1700.0, -50.0, 150.0);
    let r = plan(
        &model,
        &entry,
        &Vector3::new(1700.0, -50.0, 100.0),
        &JointVector::ZERO,
        &JointLimits::default(),
        &IkOptions::default(),
    );
    match r {
        Err(TargetError::OutsideJointLimits {
            joint, value_rad, ..
        }) => {
            assert_eq!(joint, 6, "{r:?}");
            assert!(
                (value_rad.abs() - std::f64::consts::PI).abs() < 1e-6,
                "{r:?}"
            );
        }
        other => panic!("{other:?}"),
    }
    // Tilted by about 1.1 deg: planned, every joint inside its counts.
    let target = Vector3::new(1700.0, -49.0, 100.0);
    let p = plan(
        &model,
        &entry,
        &target,
        &JointVector::ZERO,
        &limits,
        &IkOptions::default(),
    )
    .unwrap();
    assert_eq!(
        limits.violation_beyond(&p.q_rad, 0.0),
        None,
        "{:?}",
        p.q_rad
    );
    let tool = model.tool_in_base(&p.q_rad).unwrap();
    assert!((tool.translation_mm - entry).norm() < 1e-6);
    let cfg = navi::arm_config::ArmConfig::default();
    let m = joint_move(&JointVector::ZERO, &p, &limits).unwrap();
    for (c, j) in m.target_counts.iter().zip(cfg.joints.iter()) {
        assert!((j.min_counts..=j.max_counts).contains(c), "{c} {j:?}");
    }
}

#[test]
fn wrap_into_moves_angles_by_whole_turns_only_when_that_helps() {
    let limits = count_exact_limits();
    let pi = std::f64::consts::PI;
    // 200 deg is outside +-179 deg; a turn back brings it to -160 deg.
    let deg = pi / 180.0;
    let q = JointVector([0.1, 0.0, 0.0, 200.0 * deg, 0.0, -190.0 * deg]);
    let w = limits.wrap_into(&q);
    assert!((w.0[3] - (-160.0 * deg)).abs() < 1e-12, "{w:?}");
    assert!((w.0[5] - 170.0 * deg).abs() < 1e-12, "{w:?}");
    assert_eq!(w.0[0], 0.1);
    // +-pi itself: no turn brings it inside +-179 deg; it stays (and is
    // refused as outside).
    let q = JointVector([0.0, 0.0, 0.0, 0.0, 0.0, pi]);
    assert!(limits.violation(&limits.wrap_into(&q)).is_some());
    // q1 beyond its +-60 deg stays where it is (a turn does not help).
    let q = JointVector([1.5, 0.0, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(limits.wrap_into(&q), q);
}

#[test]
fn absurd_coordinates_are_refused_with_the_reach() {
    // Issue 9 #7: `--target-mm 1e308,-1e308,1e308` planned with depth NaN.
    let model = NaviModel::nominal();
    let limits = count_exact_limits();
    let opts = IkOptions::default();
    let entry = Vector3::new(1700.0, -50.0, 150.0);
    let huge = Vector3::new(1e308, -1e308, 1e308);
    let r = plan(&model, &entry, &huge, &JointVector::ZERO, &limits, &opts);
    match r {
        Err(TargetError::DepthBeyondReach { depth_mm, reach_mm }) => {
            assert!(depth_mm > reach_mm);
            assert!(reach_mm > 1000.0 && reach_mm < 3100.0, "{reach_mm}");
        }
        other => panic!("{other:?}"),
    }
    let text = r.unwrap_err().to_string();
    assert!(text.contains("reach of 2807"), "{text}");
    let r = plan(&model, &huge, &entry, &JointVector::ZERO, &limits, &opts);
    assert!(
        matches!(r, Err(TargetError::EntryOutOfReach { .. })),
        "{r:?}"
    );
    // A depth of 5 m from a reachable entry: refused, not planned.
    let deep = entry + Vector3::new(0.0, 0.0, -5000.0);
    let r = plan(&model, &entry, &deep, &JointVector::ZERO, &limits, &opts);
    assert!(
        matches!(r, Err(TargetError::DepthBeyondReach { .. })),
        "{r:?}"
    );
}

#[test]
fn every_tool_position_is_within_the_reach() {
    let mut rng = SplitMix64::new(3);
    let model = NaviModel::new(&random_params(&mut rng, 1.0, 0.01));
    let reach = model.reach_mm();
    for _ in 0..2000 {
        let q = JointVector(std::array::from_fn(|_| (rng.uniform() - 0.5) * 6.2));
        if let Ok(t) = model.tool_in_base(&q) {
            assert!(t.translation_mm.norm() <= reach);
        }
    }
}

#[test]
fn joint_move_travels_through_the_counts_not_the_short_way_round() {
    let model = NaviModel::nominal();
    let limits = count_exact_limits();
    let p = plan(
        &model,
        &Vector3::new(1700.0, -50.0, 150.0),
        &Vector3::new(1700.0, -49.0, 100.0),
        &JointVector::ZERO,
        &limits,
        &IkOptions::default(),
    )
    .unwrap();
    // q6 is planned near -3.11 rad; from +3.0 the joint turns through its
    // counts (through 0), not the 0.17 rad "short way" across the wrap.
    let q6 = p.q_rad.0[5];
    assert!(q6 < -3.0, "{q6}");
    let mut from = p.q_rad;
    from.0[5] = 3.0;
    let m = joint_move(&from, &p, &limits).unwrap();
    assert!((m.travel_rad - (3.0 - q6)).abs() < 1e-9, "{}", m.travel_rad);
    assert_eq!(
        m.duration_ms,
        ((3.0 - q6) / EXECUTE_SPEED_RAD_S * 1000.0).round() as u16
    );
    // Already there: the shortest move.
    let m = joint_move(&p.q_rad, &p, &limits).unwrap();
    assert_eq!(m.duration_ms, (EXECUTE_MIN_TIME_S * 1000.0) as u16);
    // A plan outside the limits is never turned into a move.
    let mut bad = p;
    bad.q_rad.0[4] = 2.5;
    assert!(matches!(
        joint_move(&p.q_rad, &bad, &limits),
        Err(TargetError::OutsideJointLimits { joint: 5, .. })
    ));
}
