use navi_fluoro::calib::*;
use navi_fluoro::render::*;
use std::time::Instant;
fn err(views: &[ViewPoints], truth: &RenderTruth) -> f64 {
    let (mut s, mut n) = (0.0, 0.0);
    for (v, t) in views.iter().zip(&truth.centres_px) {
        for (a, b) in v.points_px.iter().zip(t) {
            s += (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2);
            n += 1.0;
        }
    }
    (s / n).sqrt()
}
fn main() {
    let mut cfg = RenderConfig::bench(11);
    if let Ok(v) = std::env::var("NOISE") {
        cfg.noise_sigma = v.parse().unwrap();
    }
    if let Ok(v) = std::env::var("BLUR") {
        cfg.blur_sigma_px = v.parse().unwrap();
    }
    if let Ok(v) = std::env::var("SS") {
        cfg.supersample = v.parse().unwrap();
    }
    let t0 = Instant::now();
    let (images, truth) = render_set(&cfg).unwrap();
    eprintln!("render {:?}", t0.elapsed());
    let named: Vec<(String, _)> = truth.images.iter().cloned().zip(images.clone()).collect();
    let t0 = Instant::now();
    let mut views: Vec<ViewPoints> = named
        .iter()
        .map(|(n, i)| detect_board(n, i, &cfg.pattern).unwrap())
        .collect();
    eprintln!(
        "detect {:?} err vs truth {:.4}",
        t0.elapsed(),
        err(&views, &truth)
    );
    let opts = CalibOptions::default();
    let t0 = Instant::now();
    let (mut cam, _) = calibrate_points(&views, &cfg.pattern, [640, 480], None, &opts).unwrap();
    eprintln!(
        "calib {:?} rms {:.4} K {:?}",
        t0.elapsed(),
        cam.reprojection_rms_px,
        cam.K
    );
    // Also calibrate from the true centres.
    let tv: Vec<ViewPoints> = truth
        .centres_px
        .iter()
        .map(|c| ViewPoints {
            name: String::new(),
            points_px: c.clone(),
        })
        .collect();
    let (tc, _) = calibrate_points(&tv, &cfg.pattern, [640, 480], None, &opts).unwrap();
    eprintln!(
        "from truth rms {:.5} K {:?} d {:?}",
        tc.reprojection_rms_px, tc.K, tc.distortion
    );
    let imgs: Vec<_> = images.iter().collect();
    for _ in 0..4 {
        let t0 = Instant::now();
        views = navi_fluoro::refine::refine_points(&cam, &imgs, &views, &cfg.pattern);
        eprintln!(
            "refine {:?} err vs truth {:.4}",
            t0.elapsed(),
            err(&views, &truth)
        );
        let t0 = Instant::now();
        cam = calibrate_points(&views, &cfg.pattern, [640, 480], Some(&cam), &opts)
            .unwrap()
            .0;
        eprintln!(
            "calib {:?} rms {:.4} K {:?}",
            t0.elapsed(),
            cam.reprojection_rms_px,
            cam.K
        );
    }
}
