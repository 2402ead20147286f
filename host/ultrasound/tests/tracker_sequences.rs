//! The tracker on rendered sequences: error bound against the ground truth,
//! dropout frames (no detection, the Kalman prediction given, the track
//! kept), loss and re-acquisition, and the Kalman output steadier than the
//! raw detections.

use navi_us::render::{render_sequence, RenderParams};
use navi_us::sequence::{error_stats, jitter_px};
use navi_us::{GreyImage, NoDetection, TrackState, Tracker, TrackerParams};

fn params_for(p: &RenderParams) -> TrackerParams {
    TrackerParams::from_mm(0.875 * p.radius_mm, 1.125 * p.radius_mm, p.pixel_mm).unwrap()
}

#[test]
fn rendered_sequence_is_tracked_within_a_pixel() {
    let p = RenderParams {
        frames: 40,
        seed: 5,
        dropout_probability: 0.08,
        ..RenderParams::default()
    };
    let (frames, truth) = render_sequence(&p).unwrap();
    assert!(truth.frames.iter().any(|f| f.dropout), "seed has a dropout");
    let mut t = Tracker::new(params_for(&p)).unwrap();
    let (mut raw, mut filt, mut gt) = (Vec::new(), Vec::new(), Vec::new());
    let mut visible = 0;
    for (img, f) in frames.iter().zip(&truth.frames) {
        let r = t.process(img, f.t_s);
        if f.dropout {
            // Dropout: no detection, said why, the filter coasts, the track stays.
            assert!(r.detection.is_none(), "frame {}", f.frame);
            // Black, or only the faint near-field band when the crop has it.
            assert!(
                matches!(
                    r.no_detection,
                    Some(NoDetection::EmptyImage | NoDetection::LowSupport { .. })
                ),
                "frame {}: {:?}",
                f.frame,
                r.no_detection
            );
            assert!(r.filtered_center_px.is_some(), "frame {}", f.frame);
            assert!(matches!(r.state, TrackState::Tracking { missed: 1.. }));
        } else {
            visible += 1;
        }
        raw.push(r.detection.map(|c| c.center_px));
        filt.push(r.filtered_center_px);
        gt.push((!f.dropout).then_some(f.center_px));
    }
    let e_raw = error_stats(&raw, &gt);
    let e_filt = error_stats(&filt, &gt);
    // Jitter over the frames where both exist, of the error against truth
    // (the motion's own curvature is not noise) and of the track itself.
    let both = |a: &[Option<[f64; 2]>], b: &[Option<[f64; 2]>]| -> Vec<Option<[f64; 2]>> {
        a.iter().zip(b).map(|(x, y)| x.and(*y).and(*x)).collect()
    };
    let minus = |a: &[Option<[f64; 2]>]| -> Vec<Option<[f64; 2]>> {
        a.iter()
            .zip(&gt)
            .map(|(x, g)| {
                Some([
                    x.as_ref()?[0] - g.as_ref()?[0],
                    x.as_ref()?[1] - g.as_ref()?[1],
                ])
            })
            .collect()
    };
    let (raw_b, filt_b) = (both(&raw, &filt), both(&filt, &raw));
    let (j_raw, j_filt) = (jitter_px(&minus(&raw_b)), jitter_px(&minus(&filt_b)));
    println!(
        "track jitter raw {:.3} filtered {:.3}",
        jitter_px(&raw_b),
        jitter_px(&filt_b)
    );
    println!("raw {e_raw:?} jitter {j_raw:.3}; filtered {e_filt:?} jitter {j_filt:.3}");
    assert!(
        e_raw.n as f64 >= 0.9 * visible as f64,
        "{} of {visible}",
        e_raw.n
    );
    assert!(e_raw.mean_px < 0.8 && e_raw.max_px < 2.5, "{e_raw:?}");
    assert!(e_filt.mean_px < 1.5, "{e_filt:?}");
    assert!(j_filt < j_raw, "Kalman jitter {j_filt} vs raw {j_raw}");
}

#[test]
fn a_long_dropout_drops_the_track_and_it_is_reacquired() {
    let p = RenderParams {
        frames: 20,
        seed: 9,
        dropout_probability: 0.0,
        ..RenderParams::default()
    };
    let (frames, truth) = render_sequence(&p).unwrap();
    let params = params_for(&p);
    let mut t = Tracker::new(params).unwrap();
    let black = GreyImage::filled(p.width, p.height, 0.0).unwrap();
    let mut dt = 0.0;
    for (k, f) in truth.frames.iter().enumerate() {
        // Frames 5..5+max_missed+1 are black: lost contact.
        let lost = (5..6 + params.max_missed as usize).contains(&k);
        let r = t.process(if lost { &black } else { &frames[k] }, f.t_s);
        dt = f.t_s;
        if lost {
            assert!(r.detection.is_none());
            // Coasting at first, dropped after at most max_missed misses
            // (one more if frame 4 already missed).
            if k >= 5 + params.max_missed as usize {
                assert_eq!(r.state, TrackState::Searching, "frame {k}");
                assert!(r.filtered_center_px.is_none());
            } else if k == 5 {
                assert!(matches!(r.state, TrackState::Tracking { missed: 1.. }));
                assert!(r.filtered_center_px.is_some());
            }
        } else if k > 5 {
            // Re-acquired on the whole image, within a pixel or two.
            let c = r.detection.expect("re-acquired").center_px;
            let e = (c[0] - f.center_px[0]).hypot(c[1] - f.center_px[1]);
            assert!(e < 2.0, "frame {k}: {c:?} vs {:?}", f.center_px);
            assert_eq!(r.state, TrackState::Tracking { missed: 0 });
        }
    }
    assert!(dt > 0.0);
}

#[test]
fn bad_parameters_are_refused() {
    assert!(TrackerParams::from_mm(5.0, 4.0, 0.2).is_err());
    assert!(TrackerParams::from_mm(4.0, 5.0, 0.0).is_err());
    assert!(TrackerParams::from_mm(f64::NAN, 5.0, 0.2).is_err());
    let mut p = TrackerParams::from_mm(4.0, 5.0, 0.2).unwrap();
    p.kalman.measurement_var = -1.0;
    let e = Tracker::new(p).unwrap_err();
    assert!(e.to_string().contains("measurement variance"), "{e}");
}

#[test]
fn tiny_and_odd_images_do_not_panic() {
    let mut t = Tracker::new(TrackerParams::from_mm(1.0, 2.0, 0.2).unwrap()).unwrap();
    for (w, h) in [(1, 1), (2, 7), (3, 3), (40, 1)] {
        let img = GreyImage::from_pixels(w, h, (0..w * h).map(|i| i as f32).collect()).unwrap();
        let r = t.process(&img, 0.0);
        assert!(r.detection.is_none(), "{w}x{h}");
    }
}
