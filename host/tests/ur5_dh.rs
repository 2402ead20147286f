//! navi-ur5's own UR5 forward kinematics and Jacobian against the host's
//! generic DH chain (`navi::kinematics::dh::UR5`): one table, two
//! implementations, equal to 1e-12; and the closed-form IK against FK on
//! 10 000 random poses (every reachable branch within 1e-9 mm).

use navi::kinematics::dh::UR5;
use navi::kinematics::JointVector;
use navi_ur5::kinematics::{self, DH_ALPHA_RAD, DH_A_MM, DH_D_MM};

fn lcg(seed: &mut u64) -> f64 {
    *seed = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (*seed >> 11) as f64 / (1u64 << 53) as f64
}

#[test]
fn same_table_as_the_generic_dh_model() {
    for i in 0..6 {
        assert_eq!(UR5.links[i].d_mm, DH_D_MM[i]);
        assert_eq!(UR5.links[i].a_mm, DH_A_MM[i]);
        assert_eq!(UR5.links[i].alpha_rad, DH_ALPHA_RAD[i]);
        assert_eq!(UR5.links[i].theta_offset_rad, 0.0);
    }
}

#[test]
fn fk_and_jacobian_equal_the_generic_dh_chain() {
    let mut seed = 3;
    for _ in 0..2000 {
        let q: [f64; 6] =
            core::array::from_fn(|_| (lcg(&mut seed) * 2.0 - 1.0) * 2.0 * std::f64::consts::PI);
        let mine = kinematics::flange_in_base(&q);
        let (generic, jac_generic) = UR5.jacobian(&JointVector(q));
        assert!((mine.rotation - generic.rotation).amax() < 1e-12);
        assert!((mine.translation_mm - generic.translation_mm).amax() < 1e-12);
        let (_, jac) = kinematics::jacobian(&q);
        assert!((jac - jac_generic).amax() < 1e-12);
    }
}

#[test]
fn ik_matches_fk_on_10000_random_poses() {
    let mut seed = 99;
    let (mut worst_mm, mut worst_rad, mut solutions) = (0.0f64, 0.0f64, 0usize);
    for _ in 0..10_000 {
        let q: [f64; 6] =
            core::array::from_fn(|_| (lcg(&mut seed) * 2.0 - 1.0) * std::f64::consts::PI);
        let pose = UR5.flange_in_base(&JointVector(q));
        let target = kinematics::Pose {
            rotation: pose.rotation,
            translation_mm: pose.translation_mm,
        };
        let branches = kinematics::inverse(&target, q[5]);
        let mut any = false;
        for s in branches.iter().flatten() {
            let back = UR5.flange_in_base(&JointVector(s.q_rad));
            let fk = kinematics::Pose {
                rotation: back.rotation,
                translation_mm: back.translation_mm,
            };
            let (dp, dr) = fk.distance_to(&target);
            worst_mm = worst_mm.max(dp);
            worst_rad = worst_rad.max(dr);
            solutions += 1;
            any = true;
        }
        assert!(any, "no branch for a reachable pose {q:?}");
    }
    println!("{solutions} solutions, worst {worst_mm:e} mm, {worst_rad:e} rad");
    assert!(worst_mm < 1e-9, "{worst_mm}");
    assert!(worst_rad < 1e-9, "{worst_rad}");
}
