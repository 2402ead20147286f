//! The arm as the live view draws it: named points of the nominal Navi-Robot
//! chain (base, four-bar, joint frames, tool and needle axis) in the base
//! frame, mm, computed here on the host so the page only draws lines.
//!
//! The chain is walked with the same elementary transforms, geometry
//! ([`NAVI_GEOMETRY`]) and four-bar solution ([`four_bar`]) as
//! [`NaviModel::tool_in_base`]; the test `tool_point_matches_the_model`
//! keeps the two from drifting apart.

use crate::kinematics::{four_bar, JointVector, KinematicsError, NaviModel, Pose, NAVI_GEOMETRY};
use nalgebra::{Matrix3, Vector3};
use serde::Serialize;
use std::f64::consts::{FRAC_PI_2, PI};

/// Length of the needle axis drawn beyond the tool point, mm.
pub const NEEDLE_DRAW_MM: f64 = 300.0;

/// One drawn point of the arm.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ScenePoint {
    pub name: &'static str,
    pub p_mm: [f64; 3],
}

/// The arm at one set of joint angles: points and the links between them
/// (pairs of indices into `points`, with a kind the page colours).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Scene {
    pub q_rad: [f64; 6],
    pub points: Vec<ScenePoint>,
    /// `(from, to, kind)`: kind is `base`, `fourbar`, `link`, `tool` or `needle`.
    pub links: Vec<(usize, usize, &'static str)>,
    /// Rotation axis of joints q1..q6 in the base frame (unit vectors), at
    /// the joint points `O1`, `J2`..`J6`.
    pub axes: Vec<[f64; 3]>,
}

fn rx(t: f64) -> Pose {
    let (s, c) = t.sin_cos();
    Pose::new(
        Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c),
        Vector3::zeros(),
    )
}
fn ry(t: f64) -> Pose {
    let (s, c) = t.sin_cos();
    Pose::new(
        Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c),
        Vector3::zeros(),
    )
}
fn rz(t: f64) -> Pose {
    let (s, c) = t.sin_cos();
    Pose::new(
        Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0),
        Vector3::zeros(),
    )
}
fn d(x: f64, y: f64, z: f64) -> Pose {
    Pose::new(Matrix3::identity(), Vector3::new(x, y, z))
}

fn arr(v: &Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

/// The nominal arm at `q` (rad). Refuses non-finite angles and crank
/// angles where the four-bar cannot close, like the model.
pub fn scene(q: &JointVector) -> Result<Scene, KinematicsError> {
    if let Some(joint) = q.0.iter().position(|v| !v.is_finite()) {
        return Err(KinematicsError::NonFiniteJoint { joint });
    }
    let g = NAVI_GEOMETRY;
    let fb = four_bar(q.0[0], g.l1_mm, g.l2_mm, g.l3_mm, g.l4_mm, g.delta_rad)?;
    let mut points = Vec::new();
    let mut axes = Vec::new();
    let push = |points: &mut Vec<ScenePoint>, name, p: &Vector3<f64>| {
        points.push(ScenePoint { name, p_mm: arr(p) });
        points.len() - 1
    };
    let base = push(&mut points, "base", &Vector3::zeros());
    let column = Pose::IDENTITY.then(&d(0.0, 0.0, g.d0_mm));
    let col = push(&mut points, "column", &column.translation_mm);
    // Frame 0: the four-bar plane; O1 is the crank's pivot (joint q1).
    let frame0 = column.then(&d(g.a0_mm, 0.0, 0.0)).then(&rx(FRAC_PI_2));
    let o1 = push(&mut points, "O1", &frame0.translation_mm);
    axes.push(arr(&frame0.rotation.column(2).into_owned()));
    // Ground pivot of the rocker: L4 at delta in frame 0.
    let ground = frame0.transform_point(&Vector3::new(
        g.l4_mm * g.delta_rad.cos(),
        g.l4_mm * g.delta_rad.sin(),
        0.0,
    ));
    let o4 = push(&mut points, "O4", &ground);
    let hinge_a = frame0.then(&rz(q.0[0])).then(&d(g.l1_mm, 0.0, 0.0));
    let a = push(&mut points, "A", &hinge_a.translation_mm);
    // The coupler turns to beta in frame 0.
    let coupler = hinge_a.then(&rz(fb.beta_rad - q.0[0]));
    let b_pose = coupler.then(&d(g.l2_mm, 0.0, 0.0));
    let b = push(&mut points, "B", &b_pose.translation_mm);
    let mut t = b_pose
        .then(&rz(FRAC_PI_2))
        .then(&d(g.a1_mm, 0.0, 0.0))
        .then(&rx(-FRAC_PI_2));
    const NAMES: [&str; 5] = ["J2", "J3", "J4", "J5", "J6"];
    let offset_rad = [0.0, 0.0, 0.0, -FRAC_PI_2, 0.0];
    let after_q = [
        d(g.a2_mm, 0.0, 0.0),
        d(g.a3_mm, 0.0, 0.0),
        d(0.0, 0.0, -g.d4_mm).then(&rx(FRAC_PI_2)),
        rx(-FRAC_PI_2),
        d(0.0, 0.0, g.c6_mm)
            .then(&d(0.0, g.b6_mm, 0.0))
            .then(&ry(5.0 * PI / 4.0))
            .then(&d(0.0, 0.0, -g.a6_mm)),
    ];
    let mut joint_idx = Vec::new();
    for j in 0..5 {
        joint_idx.push(push(&mut points, NAMES[j], &t.translation_mm));
        axes.push(arr(&t.rotation.column(2).into_owned()));
        t = t.then(&rz(q.0[j + 1] + offset_rad[j])).then(&after_q[j]);
    }
    let tool = push(&mut points, "tool", &t.translation_mm);
    // The needle runs along the tool frame's +x (NCS convention, as
    // targeting plans it), not its z.
    let tip = t.transform_point(&Vector3::new(NEEDLE_DRAW_MM, 0.0, 0.0));
    let needle = push(&mut points, "needle", &tip);
    let mut links = vec![
        (base, col, "base"),
        (col, o1, "base"),
        (o1, o4, "fourbar"),
        (o1, a, "fourbar"),
        (a, b, "fourbar"),
        (o4, b, "fourbar"),
        (b, joint_idx[0], "link"),
    ];
    for w in joint_idx.windows(2) {
        links.push((w[0], w[1], "link"));
    }
    links.push((joint_idx[4], tool, "tool"));
    links.push((tool, needle, "needle"));
    Ok(Scene {
        q_rad: q.0,
        points,
        links,
        axes,
    })
}

/// The tool pose of the nominal model (for the cross-check and callers
/// that want the model's own number).
pub fn model_tool_mm(q: &JointVector) -> Result<[f64; 3], KinematicsError> {
    NaviModel::nominal()
        .tool_in_base(q)
        .map(|p| arr(&p.translation_mm))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tool(s: &Scene) -> [f64; 3] {
        s.points.iter().find(|p| p.name == "tool").unwrap().p_mm
    }

    #[test]
    fn tool_point_matches_the_model() {
        for q in [
            [0.0; 6],
            [0.2, -0.3, 0.4, 0.1, -0.2, 0.3],
            [-0.8, 1.2, -2.0, 2.5, 1.5, -3.0],
        ] {
            let q = JointVector(q);
            let s = scene(&q).unwrap();
            let m = model_tool_mm(&q).unwrap();
            for k in 0..3 {
                assert!(
                    (tool(&s)[k] - m[k]).abs() < 1e-9,
                    "{q:?}: {:?} vs {m:?}",
                    tool(&s)
                );
            }
        }
    }

    #[test]
    fn needle_is_drawn_along_the_models_needle_axis() {
        let q = JointVector([0.2, -0.3, 0.4, 0.1, -0.2, 0.3]);
        let s = scene(&q).unwrap();
        let p = |n: &str| Vector3::from(s.points.iter().find(|p| p.name == n).unwrap().p_mm);
        let drawn = (p("needle") - p("tool")) / NEEDLE_DRAW_MM;
        let model = NaviModel::nominal().tool_in_base(&q).unwrap();
        let axis = model.rotation.column(0).into_owned();
        assert!((drawn - axis).norm() < 1e-9, "{drawn:?} vs {axis:?}");
    }

    #[test]
    fn four_bar_links_keep_their_lengths() {
        let s = scene(&JointVector([0.5, 0.0, 0.0, 0.0, 0.0, 0.0])).unwrap();
        let p = |n: &str| Vector3::from(s.points.iter().find(|p| p.name == n).unwrap().p_mm);
        assert!(((p("B") - p("O4")).norm() - NAVI_GEOMETRY.l3_mm).abs() < 1e-9);
        assert!(((p("A") - p("O1")).norm() - NAVI_GEOMETRY.l1_mm).abs() < 1e-9);
    }

    #[test]
    fn refuses_non_finite_angles() {
        assert!(scene(&JointVector([0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0])).is_err());
    }
}
