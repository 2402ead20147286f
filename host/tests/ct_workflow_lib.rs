//! `navi::workflow::ct` without an arm: the registration file, plan from
//! CT against targeting, the TRE prediction, the touch's averaging and CSV.

use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use navi::arm_config::{ProbeSettings, RAD_PER_COUNT};
use navi::kinematics::dataset::{generate, DatasetSpec};
use navi::kinematics::ik::IkOptions;
use navi::kinematics::targeting;
use navi::kinematics::{ErrorParams, JointLimits, JointVector, NaviModel};
use navi::workflow::ct::{
    self, average_samples, fitzpatrick_tre_mm, marker_from_joints, plan_from_ct, CtPlanError,
    PredictedError, Registration, RegistrationAccuracy, RegistrationError, TouchError, TouchSample,
    TOUCH_STILL_COUNTS,
};

/// A calibrated model with small errors (not the nominal one, so a test
/// that ignored the model would fail).
fn calibrated() -> NaviModel {
    // The dataset generator's true parameters (0.5 mm, 0.2 deg spreads).
    let spec = DatasetSpec {
        poses: 4,
        ..DatasetSpec::default()
    };
    let params = generate(&spec, &JointLimits::default()).true_params;
    assert_ne!(params, ErrorParams::NOMINAL);
    NaviModel::new(&params)
}

fn rcs_from_ct() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(900.0, -150.0, 60.0),
        UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1),
    )
}

/// Entry and target in RCS the arm reaches (tool pose at known angles).
fn reachable(model: &NaviModel) -> (Vector3<f64>, Vector3<f64>) {
    let q = JointVector([0.1, 0.2, -0.3, 0.2, 0.4, 0.1]);
    let tool = model.tool_in_base(&q).unwrap();
    let e = tool.translation_mm;
    let t = e + tool.rotation.column(0).into_owned() * 60.0;
    (e, t)
}

#[test]
fn plan_from_ct_is_targeting_on_the_mapped_points() {
    let model = calibrated();
    let limits = JointLimits::default();
    let iso = rcs_from_ct();
    let (e_rcs, t_rcs) = reachable(&model);
    let e_ct = iso.inverse_transform_point(&e_rcs.into()).coords;
    let t_ct = iso.inverse_transform_point(&t_rcs.into()).coords;
    let from = JointVector([0.0; 6]);
    let plan = plan_from_ct(&iso, &e_ct, &t_ct, &model, &limits, &from, None).unwrap();
    let direct = targeting::plan(
        &model,
        &e_rcs,
        &t_rcs,
        &from,
        &limits,
        &IkOptions::default(),
    )
    .unwrap();
    assert!((plan.entry_rcs_mm - e_rcs).norm() < 1e-9);
    assert!((plan.target_rcs_mm - t_rcs).norm() < 1e-9);
    for (a, b) in plan.needle.q_rad.0.iter().zip(direct.q_rad.0) {
        assert!((a - b).abs() < 1e-9, "{a} vs {b}");
    }
    assert!((plan.needle.depth_mm - 60.0).abs() < 1e-6);
    assert!(matches!(plan.predicted, PredictedError::Unknown { .. }));
    // The needle tip on the model at the planned joints is at the entry.
    let tool = model.tool_in_base(&plan.needle.q_rad).unwrap();
    assert!((tool.translation_mm - e_rcs).norm() < 0.01);
}

#[test]
fn plan_from_ct_refuses_what_targeting_refuses_and_bad_numbers() {
    let model = calibrated();
    let limits = JointLimits::default();
    let iso = rcs_from_ct();
    let from = JointVector([0.0; 6]);
    let nan = Vector3::new(f64::NAN, 0.0, 0.0);
    let ok = Vector3::new(0.0, 0.0, 0.0);
    assert!(matches!(
        plan_from_ct(&iso, &nan, &ok, &model, &limits, &from, None),
        Err(CtPlanError::NonFinite { .. })
    ));
    // 5 km away: out of reach, refused with targeting's reason.
    let far = Vector3::new(5.0e6, 0.0, 0.0);
    let e = plan_from_ct(&iso, &far, &ok, &model, &limits, &from, None).unwrap_err();
    assert!(matches!(e, CtPlanError::Target(_)), "{e}");
    assert!(e.to_string().contains("out of reach"), "{e}");
}

fn reg_json(m: [[f64; 4]; 4], extra: &str) -> String {
    format!(
        "{{\"fixed_from_moving\": {}{extra}}}",
        serde_json::to_string(&m).unwrap()
    )
}

#[test]
fn the_registration_file_is_read_and_checked() {
    let iso = rcs_from_ct();
    let rows = ct::matrix_rows(&iso);
    let reg =
        Registration::from_json(&reg_json(rows, ", \"fre_mm\": 0.4, \"pairs\": [[0,1]]")).unwrap();
    assert!(
        (reg.rcs_from_ct.to_homogeneous() - iso.to_homogeneous())
            .abs()
            .max()
            < 1e-12
    );
    assert_eq!(reg.accuracy.fre_mm, Some(0.4));
    // Per-marker FRE: their RMS.
    let reg = Registration::from_json(&reg_json(rows, ", \"fre_mm\": [3, 4]")).unwrap();
    assert!((reg.accuracy.fre_mm.unwrap() - 12.5f64.sqrt()).abs() < 1e-12);

    let mut scaled = rows;
    for r in scaled.iter_mut().take(3) {
        for v in r.iter_mut().take(3) {
            *v *= 1.01;
        }
    }
    let mut mirrored = rows;
    for r in mirrored.iter_mut().take(3) {
        r[0] = -r[0];
    }
    let mut bottom = rows;
    bottom[3][0] = 0.5;
    let mut far = rows;
    far[0][3] = 1e6;
    for (text, want) in [
        ("not json".to_string(), "not a JSON object"),
        ("[1, 2]".to_string(), "not a JSON object"),
        ("{\"fre_mm\": 1}".to_string(), "no \"fixed_from_moving\""),
        ("{\"fixed_from_moving\": [[1,0,0,0]]}".to_string(), "1 rows"),
        (reg_json(scaled, ""), "scale or a reflection"),
        (reg_json(mirrored, ""), "scale or a reflection"),
        (reg_json(bottom, ""), "bottom row"),
        (reg_json(far, ""), "units mm"),
        (reg_json(rows, ", \"fre_mm\": -1"), "fre_mm"),
        (reg_json(rows, ", \"moving_mm\": [[1, 2]]"), "moving_mm"),
    ] {
        let e = Registration::from_json(&text).unwrap_err();
        assert!(e.to_string().contains(want), "{text}: {e}");
    }
    let e = Registration::from_json(
        "{\"fixed_from_moving\": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,null]]}",
    )
    .unwrap_err();
    assert!(matches!(e, RegistrationError::BadMatrix { .. }), "{e}");
    let e = Registration::load(std::path::Path::new("/nonexistent/reg.json")).unwrap_err();
    assert!(matches!(e, RegistrationError::Io { .. }), "{e}");
}

#[test]
fn tre_follows_fitzpatrick_west() {
    // Four fiducials at the corners of a square in z = 0, side 2a: the
    // principal axes are x, y, z; f_x^2 = f_y^2 = a^2 (the mean squared
    // distance from each in-plane axis), f_z^2 = 2 a^2.
    let a = 50.0;
    let fid = [
        Vector3::new(a, a, 0.0),
        Vector3::new(-a, a, 0.0),
        Vector3::new(-a, -a, 0.0),
        Vector3::new(a, -a, 0.0),
    ];
    let fle = 1.0;
    // At the centroid: TRE = FLE / sqrt(N).
    let at_centre = fitzpatrick_tre_mm(&fid, fle, &Vector3::zeros()).unwrap();
    assert!((at_centre - 0.5).abs() < 1e-12, "{at_centre}");
    // 100 mm along z: d_x^2 = d_y^2 = 100^2, d_z = 0.
    let t = Vector3::new(0.0, 0.0, 100.0);
    let expected = (fle * fle / 4.0 * (1.0 + (1e4 / (a * a) * 2.0) / 3.0)).sqrt();
    let got = fitzpatrick_tre_mm(&fid, fle, &t).unwrap();
    assert!((got - expected).abs() < 1e-9, "{got} vs {expected}");
    // Collinear fiducials: no prediction.
    let line = [
        Vector3::zeros(),
        Vector3::new(1.0, 0.0, 0.0),
        Vector3::new(2.0, 0.0, 0.0),
    ];
    assert_eq!(fitzpatrick_tre_mm(&line, fle, &t), None);

    // From reg.json data: FLE given, or estimated from FRE (1 - 2/N).
    let acc = RegistrationAccuracy {
        fle_mm: Some(fle),
        fiducials_ct_mm: fid.to_vec(),
        ..Default::default()
    };
    match PredictedError::from_accuracy(&acc, &t) {
        PredictedError::Tre { tre_mm, .. } => assert!((tre_mm - expected).abs() < 1e-9),
        other => panic!("{other:?}"),
    }
    let acc = RegistrationAccuracy {
        fre_mm: Some((0.5f64).sqrt()),
        fiducials_ct_mm: fid.to_vec(),
        ..Default::default()
    };
    match PredictedError::from_accuracy(&acc, &Vector3::zeros()) {
        PredictedError::Tre { tre_mm, source } => {
            assert!((tre_mm - 0.5).abs() < 1e-9, "{tre_mm}");
            assert!(source.contains("fre_mm"));
        }
        other => panic!("{other:?}"),
    }
    let acc = RegistrationAccuracy {
        fre_mm: Some(0.3),
        ..Default::default()
    };
    assert!(matches!(
        PredictedError::from_accuracy(&acc, &t),
        PredictedError::Unknown { .. }
    ));
}

fn sample(counts: [i32; 6]) -> TouchSample {
    TouchSample {
        angles_counts: counts.to_vec(),
        moving: vec![false; 6],
        fault: vec![false; 6],
        brake_locked: vec![false; 6],
        clutch_locked: vec![false; 6],
    }
}

#[test]
fn touch_averages_a_still_window_and_refuses_motion() {
    let base = [1000, -2000, 3000, 0, 500, -7];
    let window: Vec<TouchSample> = (0..20)
        .map(|i| {
            let mut c = base;
            c[0] += [-1, 0, 1][i % 3];
            sample(c)
        })
        .collect();
    let (q, spread) = average_samples(&window).unwrap();
    assert_eq!(spread, [2, 0, 0, 0, 0, 0]);
    let mean0 = (0..20).map(|i| [-1.0, 0.0, 1.0][i % 3]).sum::<f64>() / 20.0;
    assert!((q.0[0] - (1000.0 + mean0) * RAD_PER_COUNT).abs() < 1e-12);
    assert!((q.0[5] + 7.0 * RAD_PER_COUNT).abs() < 1e-12);

    let mut moving = window.clone();
    moving[19].angles_counts[3] += TOUCH_STILL_COUNTS + 1;
    assert_eq!(
        average_samples(&moving),
        Err(TouchError::Moving {
            joint: 4,
            spread_counts: TOUCH_STILL_COUNTS + 1
        })
    );
    let mut braked = window.clone();
    braked[7].brake_locked[2] = true;
    assert!(matches!(
        average_samples(&braked),
        Err(TouchError::NotFree { joint: 3, .. })
    ));
    assert!(average_samples(&[]).is_err());
}

#[test]
fn the_marker_is_the_probe_tip_plus_the_hole_depth_along_the_needle_axis() {
    let model = calibrated();
    let q = JointVector([0.1, 0.2, -0.3, 0.2, 0.4, 0.1]);
    let tool = model.tool_in_base(&q).unwrap();
    let probe = ProbeSettings {
        tip_in_tool_mm: [5.0, -3.0, 20.0],
        hole_depth_mm: 2.5,
    };
    let (_, tip, marker) = marker_from_joints(&model, &probe, &q).unwrap();
    let expected_tip = tool.translation_mm + tool.rotation * Vector3::new(5.0, -3.0, 20.0);
    assert!((tip - expected_tip).norm() < 1e-9);
    let axis = tool.rotation.column(0).into_owned();
    assert!((marker - (expected_tip + axis * 2.5)).norm() < 1e-9);
    // Defaults: the marker centre is the needle tip.
    let (_, tip, marker) = marker_from_joints(&model, &ProbeSettings::DEFAULT, &q).unwrap();
    assert!((tip - tool.translation_mm).norm() < 1e-12);
    assert_eq!(tip, marker);
}

#[test]
fn the_touch_csv_is_written_new_or_appended_under_its_header() {
    let dir = std::env::temp_dir().join(format!("navi-ct-csv-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let f = dir.join("touched.csv");
    let p = Vector3::new(1.0, -2.5, 3.25);
    ct::write_touch_csv(&f, &p, true).unwrap();
    ct::write_touch_csv(&f, &(p * 2.0), true).unwrap();
    assert_eq!(
        std::fs::read_to_string(&f).unwrap(),
        "x_mm,y_mm,z_mm\n1.0000,-2.5000,3.2500\n2.0000,-5.0000,6.5000\n"
    );
    ct::write_touch_csv(&f, &p, false).unwrap();
    assert_eq!(
        std::fs::read_to_string(&f).unwrap(),
        "x_mm,y_mm,z_mm\n1.0000,-2.5000,3.2500\n"
    );
    let other = dir.join("other.csv");
    std::fs::write(&other, "q1_rad,q2_rad\n1,2\n").unwrap();
    let e = ct::write_touch_csv(&other, &p, true).unwrap_err();
    assert!(e.contains("not a touched-points file"), "{e}");
    assert_eq!(
        std::fs::read_to_string(&other).unwrap(),
        "q1_rad,q2_rad\n1,2\n"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn rigid_fit_recovers_a_rigid_transform_and_refuses_a_line() {
    let iso = rcs_from_ct();
    let moving = [
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(120.0, 10.0, -5.0),
        Vector3::new(-20.0, 150.0, 30.0),
        Vector3::new(40.0, 60.0, 90.0),
    ];
    let fixed: Vec<Vector3<f64>> = moving
        .iter()
        .map(|m| iso.transform_point(&(*m).into()).coords)
        .collect();
    let (got, res) = ct::rigid_fit(&fixed, &moving).unwrap();
    assert!((got.to_homogeneous() - iso.to_homogeneous()).abs().max() < 1e-9);
    assert!(res.iter().all(|r| *r < 1e-9), "{res:?}");
    // Mirrored points: the best *rotation* (det +1), with residuals, never a reflection.
    let mirrored: Vec<Vector3<f64>> = fixed.iter().map(|p| Vector3::new(-p.x, p.y, p.z)).collect();
    let (m, res) = ct::rigid_fit(&mirrored, &moving).unwrap();
    assert!((m.rotation.to_rotation_matrix().matrix().determinant() - 1.0).abs() < 1e-9);
    assert!(res.iter().any(|r| *r > 1.0), "{res:?}");
    let line = [
        Vector3::zeros(),
        Vector3::new(1.0, 1.0, 1.0),
        Vector3::new(2.0, 2.0, 2.0),
    ];
    let e = ct::rigid_fit(&line, &line).unwrap_err();
    assert!(e.contains("collinear"), "{e}");
    assert!(ct::rigid_fit(&fixed[..2], &moving[..2]).is_err());
    assert!(ct::rigid_fit(&fixed, &moving[..3]).is_err());
}

#[test]
fn the_probe_joints_for_a_marker_seat_the_probe_in_its_hole() {
    let model = calibrated();
    let limits = JointLimits::default();
    let probe = ProbeSettings {
        tip_in_tool_mm: [4.0, -3.0, 12.0],
        hole_depth_mm: 2.5,
    };
    let q = JointVector([0.1, 0.2, -0.3, 0.2, 0.4, 0.1]);
    let (tool, _, marker) = marker_from_joints(&model, &probe, &q).unwrap();
    let axis = tool.rotation.column(0).into_owned();
    let got = ct::probe_joints_for_marker(&model, &probe, &marker, &axis, &limits).unwrap();
    let (tool2, _, reached) = marker_from_joints(&model, &probe, &got).unwrap();
    assert!((reached - marker).norm() < 0.01);
    let axis2 = tool2.rotation.column(0).into_owned();
    assert!(axis2.dot(&axis) > 1.0 - 1e-9);
    assert!(limits.violation(&got).is_none());
    // Far away: refused.
    let far = Vector3::new(1e5, 0.0, 0.0);
    assert!(ct::probe_joints_for_marker(&model, &probe, &far, &axis, &limits).is_err());
}
