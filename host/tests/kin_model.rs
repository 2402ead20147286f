//! Forward kinematics, four-bar and Jacobians of the Navi-Robot model against
//! the spec's reference values and finite-difference oracles.

// The spec prints its reference values to 4 decimals (0.7071 is 1/sqrt 2 rounded).
#![allow(clippy::approx_constant)]

use nalgebra::Vector3;
use navi::kinematics::types::rotation_log;
use navi::kinematics::{
    four_bar, ErrorParams, JointVector, KinematicsError, NaviModel, ParamKind, ERROR_PARAMS,
    PARAM_KINDS,
};
use proptest::prelude::*;

const POS_TOL_MM: f64 = 1e-3;
const ROT_TOL: f64 = 1e-4;

fn assert_position(q: [f64; 6], expected: [f64; 3]) {
    let tool_in_base = NaviModel::nominal().tool_in_base(&JointVector(q)).unwrap();
    for i in 0..3 {
        assert!(
            (tool_in_base.translation_mm[i] - expected[i]).abs() < POS_TOL_MM,
            "q={q:?}: position {:?}, expected {expected:?}",
            tool_in_base.translation_mm
        );
    }
}

#[test]
fn spec_reference_home_pose() {
    assert_position([0.0; 6], [1809.4975, 0.0, 70.5025]);
    let r = NaviModel::nominal()
        .tool_in_base(&JointVector::ZERO)
        .unwrap()
        .rotation;
    let expected = [
        [0.7071, 0.0, -0.7071],
        [0.0, 1.0, 0.0],
        [0.7071, 0.0, 0.7071],
    ];
    for (i, row) in expected.iter().enumerate() {
        for (j, v) in row.iter().enumerate() {
            assert!(
                (r[(i, j)] - v).abs() < ROT_TOL,
                "r{}{} = {}",
                i + 1,
                j + 1,
                r[(i, j)]
            );
        }
    }
}

#[test]
fn spec_reference_crank_up_and_down() {
    assert_position([0.5, 0.0, 0.0, 0.0, 0.0, 0.0], [1760.5305, 0.0, 262.2727]);
    assert_position([-0.5, 0.0, 0.0, 0.0, 0.0, 0.0], [1760.5305, 0.0, -121.2677]);
}

#[test]
fn nominal_four_bar_is_a_parallelogram() {
    for i in -10..=10 {
        let q1 = i as f64 * 0.1;
        let fb = NaviModel::nominal().four_bar(q1).unwrap();
        let beta = fb.beta_rad.rem_euclid(std::f64::consts::TAU);
        assert!(
            (beta - 1.5 * std::f64::consts::PI).abs() < 1e-12,
            "q1 {q1}: beta {beta}"
        );
        // d beta / d q1 = 0 for the parallelogram: the coupler translates.
        assert!(fb.d_beta[0].abs() < 1e-12);
    }
}

#[test]
fn four_bar_that_cannot_close_is_an_error() {
    // Coupler much too short to bridge crank and ground link.
    match four_bar(0.0, 400.0, 10.0, 400.0, 300.0, 1.5 * std::f64::consts::PI) {
        Err(KinematicsError::FourBarOpen { acos_arg, .. }) => assert!(acos_arg.abs() > 1.0),
        other => panic!("expected FourBarOpen, got {other:?}"),
    }
    let mut dk = [0.0; ERROR_PARAMS];
    dk[6] = -250.0; // L2' = 50 mm
    let model = NaviModel::new(&ErrorParams(dk));
    assert!(matches!(
        model.tool_in_base(&JointVector::ZERO),
        Err(KinematicsError::FourBarOpen { .. })
    ));
    assert!(model.identification_jacobian(&JointVector::ZERO).is_err());
}

#[test]
fn non_finite_joint_is_an_error() {
    let q = JointVector([0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0]);
    assert_eq!(
        NaviModel::nominal().tool_in_base(&q),
        Err(KinematicsError::NonFiniteJoint { joint: 1 })
    );
}

#[test]
fn four_bar_derivatives_match_finite_differences() {
    let x = [0.3, 410.0, 295.0, 402.0, 305.0, 4.70];
    let f = |x: &[f64; 6]| {
        four_bar(x[0], x[1], x[2], x[3], x[4], x[5])
            .unwrap()
            .beta_rad
    };
    let d = four_bar(x[0], x[1], x[2], x[3], x[4], x[5]).unwrap().d_beta;
    for i in 0..6 {
        let h = 1e-6;
        let (mut a, mut b) = (x, x);
        a[i] += h;
        b[i] -= h;
        let fd = (f(&a) - f(&b)) / (2.0 * h);
        assert!(
            (fd - d[i]).abs() < 1e-6,
            "d beta/d x{i}: {} vs fd {fd}",
            d[i]
        );
    }
}

fn params_strategy() -> impl Strategy<Value = ErrorParams> {
    proptest::collection::vec(-1.0f64..1.0, ERROR_PARAMS).prop_map(|v| {
        let mut dk = [0.0; ERROR_PARAMS];
        for (i, x) in v.iter().enumerate() {
            dk[i] = match PARAM_KINDS[i] {
                ParamKind::LengthMm => 2.0 * x,
                ParamKind::AngleRad => 0.01 * x,
            };
        }
        ErrorParams(dk)
    })
}

fn joints_strategy() -> impl Strategy<Value = JointVector> {
    (
        -1.0f64..1.0,
        -2.5f64..2.5,
        -2.5f64..2.5,
        -3.1f64..3.1,
        -2.0f64..2.0,
        -3.1f64..3.1,
    )
        .prop_map(|(a, b, c, d, e, f)| JointVector([a, b, c, d, e, f]))
}

proptest! {
    #[test]
    fn fast_fk_equals_elementary_product(q in joints_strategy(), p in params_strategy()) {
        let model = NaviModel::new(&p);
        let fast = model.tool_in_base(&q).unwrap();
        let slow = model.tool_in_base_elementary(&q).unwrap();
        let (dp, dr) = fast.error_to(&slow);
        prop_assert!(dp < 1e-9 && dr < 1e-12, "dp {dp} dr {dr}");
    }

    #[test]
    fn geometric_jacobian_matches_finite_differences(q in joints_strategy(), p in params_strategy()) {
        let model = NaviModel::new(&p);
        let (tool, jac) = model.jacobian(&q).unwrap();
        for j in 0..6 {
            let h = 1e-6;
            let (mut qa, mut qb) = (q, q);
            qa.0[j] += h;
            qb.0[j] -= h;
            let ta = model.tool_in_base(&qa).unwrap();
            let tb = model.tool_in_base(&qb).unwrap();
            let dv = (ta.translation_mm - tb.translation_mm) / (2.0 * h);
            let dw = (rotation_log(&(ta.rotation * tool.rotation.transpose()))
                - rotation_log(&(tb.rotation * tool.rotation.transpose()))) / (2.0 * h);
            for r in 0..3 {
                prop_assert!((jac[(r, j)] - dv[r]).abs() < 1e-4, "J[{r},{j}] {} fd {}", jac[(r, j)], dv[r]);
                prop_assert!((jac[(r + 3, j)] - dw[r]).abs() < 1e-7, "J[{},{j}] {} fd {}", r + 3, jac[(r + 3, j)], dw[r]);
            }
        }
    }

    #[test]
    fn identification_jacobian_matches_finite_differences(q in joints_strategy(), p in params_strategy()) {
        let model = NaviModel::new(&p);
        let (tool, jac) = model.identification_jacobian(&q).unwrap();
        let (fast, _) = tool.error_to(&model.tool_in_base(&q).unwrap());
        prop_assert!(fast < 1e-9);
        for k in 0..ERROR_PARAMS {
            let h = 1e-6;
            let (mut pa, mut pb) = (p, p);
            pa.0[k] += h;
            pb.0[k] -= h;
            let ta = NaviModel::new(&pa).tool_in_base(&q).unwrap();
            let tb = NaviModel::new(&pb).tool_in_base(&q).unwrap();
            let dv: Vector3<f64> = (ta.translation_mm - tb.translation_mm) / (2.0 * h);
            let dw = (rotation_log(&(ta.rotation * tool.rotation.transpose()))
                - rotation_log(&(tb.rotation * tool.rotation.transpose()))) / (2.0 * h);
            for r in 0..3 {
                prop_assert!((jac[(r, k)] - dv[r]).abs() < 1e-4, "dk{}: row {r} {} fd {}", k + 1, jac[(r, k)], dv[r]);
                prop_assert!((jac[(r + 3, k)] - dw[r]).abs() < 1e-7, "dk{}: row {} {} fd {}", k + 1, r + 3, jac[(r + 3, k)], dw[r]);
            }
        }
    }
}

#[test]
fn tool_roll_params_do_not_move_the_tip() {
    // kinematics.md: dk35, dk36 do not move the tool-tip position.
    let model = NaviModel::nominal();
    let (_, jac) = model
        .identification_jacobian(&JointVector([0.2, 0.4, -0.3, 0.5, 0.6, -0.7]))
        .unwrap();
    for k in [34, 35] {
        for r in 0..3 {
            assert!(jac[(r, k)].abs() < 1e-12);
        }
        assert!((jac.fixed_view::<3, 1>(3, k).norm() - 1.0).abs() < 1e-12);
    }
}

#[test]
fn rotation_log_is_exact_for_tiny_and_half_turn_angles() {
    use navi::kinematics::types::{rot_x, rot_y, rot_z};
    for angle in [
        1e-10,
        1e-6,
        0.3,
        2.0,
        std::f64::consts::PI - 1e-9,
        std::f64::consts::PI,
    ] {
        for (r, axis) in [
            (rot_x(angle), Vector3::x()),
            (rot_y(angle), Vector3::y()),
            (rot_z(angle) * rot_x(0.0), Vector3::z()),
        ] {
            let v = rotation_log(&r);
            let back = v.norm();
            assert!(
                (back - angle).abs() < 1e-9 * angle.max(1.0),
                "angle {angle}: {back}"
            );
            if angle < std::f64::consts::PI - 1e-6 {
                assert!((v - axis * angle).norm() < 1e-9 * angle.max(1e-3));
            } else {
                // At a half turn +axis and -axis are the same rotation.
                assert!((v.normalize().dot(&axis).abs() - 1.0).abs() < 1e-6);
            }
        }
    }
}
