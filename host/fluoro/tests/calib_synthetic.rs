//! Calibration from rendered board images recovers the true camera: K, the
//! distortion (as the ray map of K and distortion together) and the board
//! poses; and the control-point refinement of 4.3 beats the centroids.

use navi_fluoro::calib::{calibrate_images, CalibOptions};
use navi_fluoro::eval::camera_errors;
use navi_fluoro::render::{render_set, RenderConfig};

#[test]
fn recovers_camera_distortion_and_poses_from_rendered_images() {
    let cfg = RenderConfig::bench(11);
    let (images, truth) = render_set(&cfg).unwrap();
    let named: Vec<(String, _)> = truth.images.iter().cloned().zip(images.clone()).collect();

    let centroids = calibrate_images(
        &named,
        &cfg.pattern,
        &CalibOptions {
            refine_passes: 0,
            ..CalibOptions::default()
        },
    )
    .unwrap();
    let e0 = camera_errors(&centroids.camera, &truth.camera, &cfg.pattern);
    let cal = calibrate_images(&named, &cfg.pattern, &CalibOptions::default()).unwrap();
    let e = camera_errors(&cal.camera, &truth.camera, &cfg.pattern);
    eprintln!(
        "centroids: rms {:.4} px, {e0:?}",
        centroids.camera.reprojection_rms_px
    );
    eprintln!(
        "refined:   rms {:.4} px, {e:?}",
        cal.camera.reprojection_rms_px
    );
    eprintln!("rms per pass {:?}", cal.rms_history_px);

    let c = &cal.camera;
    assert_eq!(c.image_size, [640, 480]);
    assert_eq!(c.board_in_camera.len(), cfg.views);
    assert!(
        c.reprojection_rms_px < 0.02,
        "rms {}",
        c.reprojection_rms_px
    );
    assert!(e.fx_px < 0.3 && e.fy_px < 0.3, "{e:?}");
    assert!(e.cx_px < 1.5 && e.cy_px < 1.5, "{e:?}");
    assert!(c.K[0][1].abs() < 0.1, "skew {}", c.K[0][1]);
    assert!(e.distortion_field_rms_px < 0.15, "{e:?}");
    assert!(e.projection_rms_px < 0.02, "{e:?}");
    // Pose errors follow the principal point (0.45 px in cy is 0.03 deg).
    assert!(
        e.max_translation_mm < 0.3 && e.max_rotation_deg < 0.1,
        "{e:?}"
    );
    // The refinement must beat the centroids where it matters: against the
    // truth (the centroids' own rms is low because the model absorbs part
    // of their perspective bias).
    assert!(
        e.projection_rms_px < 0.5 * e0.projection_rms_px,
        "{e0:?} -> {e:?}"
    );
}

#[test]
fn refined_points_match_the_true_centres() {
    let mut cfg = RenderConfig::bench(4);
    cfg.views = 5;
    let (images, truth) = render_set(&cfg).unwrap();
    let named: Vec<(String, _)> = truth.images.iter().cloned().zip(images).collect();
    let cal = calibrate_images(&named, &cfg.pattern, &CalibOptions::default()).unwrap();
    let (mut s, mut n) = (0.0, 0.0);
    for (v, t) in cal.views.iter().zip(&truth.centres_px) {
        for (a, b) in v.points_px.iter().zip(t) {
            s += (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
            n += 1.0;
        }
    }
    let rms = (s / n).sqrt();
    eprintln!("control points vs true centres: {rms:.4} px rms");
    assert!(rms < 0.015, "{rms}");
}
