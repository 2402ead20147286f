//! Calibration from rendered board images recovers the true camera: K,
//! distortion (as the pixel displacement it causes over the image) and the
//! board poses; and the refinement of 4.3 beats the centroids.

use navi_fluoro::board::{pose_from_array, Pattern};
use navi_fluoro::calib::{calibrate_images, CalibOptions};
use navi_fluoro::camera::Camera;
use navi_fluoro::render::{project_board_point, render_set, RenderConfig};

/// RMS over a 20 px grid of the difference between the two cameras'
/// distortion maps (observed pixel of the same ideal pixel through each
/// camera's own K): a parameterisation-free distortion error.
fn distortion_map_rms_px(a: &Camera, b: &Camera) -> f64 {
    let (mut s, mut n) = (0.0, 0.0);
    for v in (0..a.image_size[1]).step_by(20) {
        for u in (0..a.image_size[0]).step_by(20) {
            let na = a.pixel_to_normalised([u as f64, v as f64]);
            let pa = a.normalised_to_pixel(a.distortion.apply(na[0], na[1]));
            let pb = b.normalised_to_pixel(b.distortion.apply(na[0], na[1]));
            s += (pa[0] - pb[0]).powi(2) + (pa[1] - pb[1]).powi(2);
            n += 1.0;
        }
    }
    (s / n).sqrt()
}

/// RMS over every view and circle of the distance between the projection of
/// the true centres through the estimate and through the truth.
fn truth_projection_rms_px(est: &Camera, truth: &Camera, pattern: &Pattern) -> f64 {
    let (mut s, mut n) = (0.0, 0.0);
    for (pe, pt) in est.board_in_camera.iter().zip(&truth.board_in_camera) {
        let (pe, pt) = (pose_from_array(pe), pose_from_array(pt));
        for p in pattern.points() {
            let a = project_board_point(est, &pe, p).unwrap();
            let b = project_board_point(truth, &pt, p).unwrap();
            s += (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
            n += 1.0;
        }
    }
    (s / n).sqrt()
}

#[test]
fn recovers_camera_distortion_and_poses_from_rendered_images() {
    let cfg = RenderConfig::bench(11);
    let (images, truth) = render_set(&cfg).unwrap();
    let named: Vec<(String, _)> = truth.images.iter().cloned().zip(images).collect();
    let cal = calibrate_images(&named, &cfg.pattern, &CalibOptions::default()).unwrap();
    let (c, t) = (&cal.camera, &truth.camera);
    eprintln!("rms history {:?}", cal.rms_history_px);
    eprintln!("K est {:?}\nK true {:?}", c.K, t.K);
    eprintln!("dist est {:?}\ndist true {:?}", c.distortion, t.distortion);
    let dmap = distortion_map_rms_px(c, t);
    let proj = truth_projection_rms_px(c, t, &cfg.pattern);
    eprintln!("distortion map rms {dmap:.4} px, truth projection rms {proj:.4} px");
    assert_eq!(c.image_size, [640, 480]);
    assert!(
        c.reprojection_rms_px < 0.05,
        "rms {}",
        c.reprojection_rms_px
    );
    for (r, cc) in [(0, 0), (1, 1), (0, 2), (1, 2)] {
        assert!(
            (c.K[r][cc] - t.K[r][cc]).abs() < 1.0,
            "K[{r}][{cc}] {} vs {}",
            c.K[r][cc],
            t.K[r][cc]
        );
    }
    assert!(c.K[0][1].abs() < 0.2, "skew {}", c.K[0][1]);
    assert!(dmap < 0.1, "distortion map {dmap}");
    assert!(proj < 0.05, "projection {proj}");
    for (pe, pt) in c.board_in_camera.iter().zip(&t.board_in_camera) {
        let (pe, pt) = (pose_from_array(pe), pose_from_array(pt));
        let dt = (pe.translation.vector - pt.translation.vector).norm();
        let da = pe.rotation.angle_to(&pt.rotation).to_degrees();
        assert!(dt < 0.3 && da < 0.05, "pose off by {dt} mm, {da} deg");
    }
    // The refinement must improve on the centroids.
    let first = cal.rms_history_px[0];
    let last = *cal.rms_history_px.last().unwrap();
    assert!(last < 0.5 * first, "refinement {first} -> {last}");
}
