//! Images the calibration must refuse, naming the image and saying why:
//! board not found (circles hidden, wrong --pattern), board orientation
//! ambiguous (turned about 90 degrees), a file that is not a PNG, an empty
//! folder, too few views, images of different sizes.

use navi_fluoro::board::{pose_from_params, Pattern};
use navi_fluoro::calib::{calibrate_dir, calibrate_images, CalibError, CalibOptions};
use navi_fluoro::grid::GridError;
use navi_fluoro::image::{GreyImage, ImageError};
use navi_fluoro::render::{gaussian_blur, render_set, render_view, RenderConfig};
use std::path::PathBuf;

fn small() -> RenderConfig {
    let mut cfg = RenderConfig::bench(2);
    cfg.camera.image_size = [320, 240];
    cfg.camera.K = [[400.0, 0.0, 161.0], [0.0, 402.0, 119.0], [0.0, 0.0, 1.0]];
    cfg.pattern = Pattern {
        cols: 6,
        rows: 4,
        pitch_mm: 10.0,
    };
    cfg.views = 4;
    cfg
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("navi-fluoro-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn named(cfg: &RenderConfig) -> Vec<(String, GreyImage)> {
    let (images, truth) = render_set(cfg).unwrap();
    truth.images.into_iter().zip(images).collect()
}

#[test]
fn board_not_found_names_the_image() {
    let cfg = small();
    let mut views = named(&cfg);
    // Paint over the left half of the third image: circles are missing.
    let img = &mut views[2].1;
    for y in 0..img.height {
        for x in 0..img.width / 2 {
            img.data[x + img.width * y] = 0.85;
        }
    }
    let e = calibrate_images(&views, &cfg.pattern, &CalibOptions::default()).unwrap_err();
    match &e {
        CalibError::Board { image, reason } => {
            assert_eq!(image, "view02.png");
            assert!(
                matches!(
                    reason,
                    GridError::TooFewBlobs { .. } | GridError::WrongSize { .. }
                ),
                "{reason}"
            );
        }
        other => panic!("{other}"),
    }
    assert!(
        e.to_string().starts_with("view02.png: board not found"),
        "{e}"
    );

    // A blank image.
    let mut views = named(&cfg);
    views[1].1 = GreyImage::filled(320, 240, 0.85);
    let e = calibrate_images(&views, &cfg.pattern, &CalibOptions::default()).unwrap_err();
    assert!(
        e.to_string().starts_with("view01.png: board not found"),
        "{e}"
    );

    // The wrong pattern size on good images.
    let wrong = Pattern {
        cols: 5,
        rows: 4,
        pitch_mm: 10.0,
    };
    let e = calibrate_images(&named(&cfg), &wrong, &CalibOptions::default()).unwrap_err();
    assert!(
        matches!(
            &e,
            CalibError::Board {
                reason: GridError::WrongSize { found: [6, 4], .. },
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("--pattern says 5x4"), "{e}");
}

#[test]
fn board_turned_ninety_degrees_is_refused_as_ambiguous() {
    let cfg = small();
    let mut views = named(&cfg);
    // The board turned 88 degrees about the optical axis, centred.
    let rot = nalgebra::UnitQuaternion::from_euler_angles(0.1, -0.15, 88f64.to_radians());
    let centre = nalgebra::Vector3::new(25.0, 15.0, 0.0);
    let t = nalgebra::Vector3::new(0.0, 0.0, 180.0) - rot * centre;
    let params = [
        rot.scaled_axis()[0],
        rot.scaled_axis()[1],
        rot.scaled_axis()[2],
        t[0],
        t[1],
        t[2],
    ];
    let img = gaussian_blur(
        &render_view(&cfg, &pose_from_params(&params)),
        cfg.blur_sigma_px,
    );
    views[3] = ("turned.png".into(), img);
    let e = calibrate_images(&views, &cfg.pattern, &CalibOptions::default()).unwrap_err();
    assert!(
        matches!(&e, CalibError::Board { image, reason: GridError::Ambiguous { .. } } if image == "turned.png"),
        "{e}"
    );
    assert!(e.to_string().contains("ambiguous"), "{e}");
}

#[test]
fn bad_png_empty_folder_too_few_views_and_size_mismatch_are_refused() {
    let cfg = small();
    let dir = scratch("refuse");
    for (name, img) in named(&cfg) {
        img.save_png(dir.join(name), false).unwrap();
    }
    std::fs::write(dir.join("view02.png"), b"\x89PNG\r\n\x1a\ntruncated").unwrap();
    let e = calibrate_dir(&dir, &cfg.pattern, &CalibOptions::default()).unwrap_err();
    assert!(
        matches!(&e, CalibError::Image(ImageError::BadPng { path, .. }) if path.ends_with("view02.png")),
        "{e}"
    );
    assert!(e.to_string().contains("view02.png"), "{e}");

    let empty = scratch("empty");
    let e = calibrate_dir(&empty, &cfg.pattern, &CalibOptions::default()).unwrap_err();
    assert!(matches!(e, CalibError::NoImages { .. }), "{e}");
    let e = calibrate_dir(
        &empty.join("missing"),
        &cfg.pattern,
        &CalibOptions::default(),
    )
    .unwrap_err();
    assert!(matches!(e, CalibError::Io { .. }), "{e}");

    let views = named(&cfg);
    let e = calibrate_images(&views[..2], &cfg.pattern, &CalibOptions::default()).unwrap_err();
    assert!(
        matches!(e, CalibError::TooFewViews { found: 2, need: 3 }),
        "{e}"
    );

    let mut views = named(&cfg);
    views[1].1 = GreyImage::filled(100, 100, 0.5);
    let e = calibrate_images(&views, &cfg.pattern, &CalibOptions::default()).unwrap_err();
    assert!(
        matches!(&e, CalibError::SizeMismatch { image, .. } if image == "view01.png"),
        "{e}"
    );

    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::remove_dir_all(&empty).unwrap();
}
