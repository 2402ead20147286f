//! Ultrasound visual servoing against the emulated UR controller (issue 15,
//! "Servoing"): the closed loop centres the probe, a dropout burst longer
//! than the deadman stops the robot, a protective stop ends the loop and
//! is reported in words.

use navi::workflow::us_servo::{run_trial, TrialConfig};

fn short() -> TrialConfig {
    TrialConfig {
        frames: 60,
        ..TrialConfig::default()
    }
}

#[test]
fn closed_loop_centres_the_probe_over_the_structure() {
    let r = run_trial(&short()).expect("trial runs");
    eprintln!(
        "frames {} mean {:.3} max {:.3} final {:.3} settling {:?} stopped_by {}",
        r.frames,
        r.centring_error_mm.mean,
        r.centring_error_mm.max,
        r.centring_error_mm.last,
        r.settling_time_s,
        r.stopped_by
    );
    assert_eq!(r.stop_kind, "finished", "{}", r.stopped_by);
    assert_eq!(r.frames, 60);
    // Started 8.9 mm off; must end centred and settled well before the end.
    assert!(r.series[0].centring_error_mm > 8.0);
    assert!(r.centring_error_mm.last < 0.5, "{:?}", r.centring_error_mm);
    let settle = r.settling_time_s.expect("settles");
    assert!(settle < 2.0, "settling {settle} s");
    // Closed loop: the structure moved in the image because the probe moved.
    let (a, b) = (r.series[0].true_center_px, r.series[59].true_center_px);
    assert!((a[0] - b[0]).abs() > 30.0, "{a:?} -> {b:?}");
    assert!(r.emulator_final_joint_speed_rad_s < 1e-9);
}

#[test]
fn dropout_burst_longer_than_the_deadman_stops_the_robot() {
    // 25 Hz frames: 10 black frames = 400 ms without a detection > 200 ms.
    let cfg = TrialConfig {
        dropout_probability: 0.0,
        dropout_bursts: vec![(8, 10)],
        ..short()
    };
    let r = run_trial(&cfg).expect("trial runs");
    eprintln!(
        "{} peak {} final {}",
        r.stopped_by, r.peak_joint_speed_rad_s, r.emulator_final_joint_speed_rad_s
    );
    assert_eq!(r.stop_kind, "deadman", "{}", r.stopped_by);
    assert!(r.stopped_by.contains("deadman"), "{}", r.stopped_by);
    // It was moving before the burst, and the emulator shows it stopped.
    assert!(
        r.peak_joint_speed_rad_s > 1e-3,
        "{}",
        r.peak_joint_speed_rad_s
    );
    assert!(r.emulator_final_joint_speed_rad_s < 1e-9);
    assert!(r.emulator_stopped_within_s.is_some());
    // Stopped one deadman bound (200 ms = 5 frames) after the last frame
    // with a detection (frame 7), not after the tracker's coasting
    // predictions ran out: the Kalman prediction is no measurement.
    assert!(r.frames <= 8 + 6, "{} frames", r.frames);
    assert!(r.frames > 8, "{} frames", r.frames);
}

#[test]
fn short_dropouts_do_not_stop_the_loop() {
    let cfg = TrialConfig {
        dropout_probability: 0.0,
        dropout_bursts: vec![(8, 3), (30, 2)],
        ..short()
    };
    let r = run_trial(&cfg).expect("trial runs");
    assert_eq!(r.stop_kind, "finished", "{}", r.stopped_by);
    assert!(r.centring_error_mm.last < 0.5);
}

#[test]
fn protective_stop_mid_run_stops_the_loop_in_words() {
    let cfg = TrialConfig {
        protective_stop_at_frame: Some(10),
        ..short()
    };
    let r = run_trial(&cfg).expect("trial runs");
    eprintln!("{}", r.stopped_by);
    assert_eq!(r.stop_kind, "safety", "{}", r.stopped_by);
    assert!(r.stopped_by.contains("protective stop"), "{}", r.stopped_by);
    assert_eq!(r.emulator_safety_mode, "protective stop");
    assert!(r.emulator_final_joint_speed_rad_s < 1e-9);
    assert!(r.frames <= 13, "{} frames", r.frames);
}

#[test]
fn follows_a_breathing_structure_and_keeps_the_axial_distance() {
    // 4 mm lateral and 4 mm axial, 6 s period, starting centred: without
    // servoing the error would reach 5.7 mm; proportional control (gain
    // 2/s) lags by about A w / k = 4 * 1.05 / 2 = 2.1 mm per axis at most.
    let cfg = TrialConfig {
        start_offset_mm: [0.0, 0.0],
        structure_motion: Some(([4.0, 4.0], 6.0)),
        dropout_probability: 0.0,
        frames: 75,
        ..TrialConfig::default()
    };
    let r = run_trial(&cfg).expect("trial runs");
    eprintln!(
        "moving: mean {:.3} max {:.3} final {:.3}",
        r.centring_error_mm.mean, r.centring_error_mm.max, r.centring_error_mm.last
    );
    assert_eq!(r.stop_kind, "finished", "{}", r.stopped_by);
    assert!(r.centring_error_mm.max < 3.0, "{:?}", r.centring_error_mm);
    // The probe really moved with it (closed loop: both axes).
    let moved = r
        .series
        .iter()
        .map(|f| f.probe_velocity_mm_s[2].abs())
        .fold(0.0, f64::max);
    assert!(moved > 1.0, "{moved}");
}
