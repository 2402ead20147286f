//! Deterministic end-to-end scenarios: the real host client, master core and
//! joint cores on the emulated arm, in emulated time (seeded, as fast as
//! possible). Each scenario checks the outcome the issue asks for: on time
//! and on target, the hand-guided joint followed, and for every fault its
//! safe outcome (motion stopped, brakes locked, the host told which joint
//! and why, nothing executed twice, nothing silently dropped).

use std::time::Duration;

use navi::link::{rad_to_counts, ArmClient, ClientError};
use navi_hil::arm::ArmConfig;
use navi_hil::i2c::SilentTarget;
use navi_hil::physics::{HandAction, JointFaults};
use navi_protocol::i2c::{opcode, FaultCode, JointMode, JointState};
use navi_protocol::link::{ErrorCode, MasterToHost};
use navi_tests::{connect, counts_of, fast_config, EmuLink};

const MODE_TIMEOUT: Duration = Duration::from_secs(10);
/// The joint firmware's step-tick period (= the physics step), ns.
const STEP_NS: u64 = navi_joint::controller::STEP_TICK_US as u64 * 1000;
/// The example move.
const Q_RAD: [f64; 6] = [0.2, -0.3, 0.4, 0.1, -0.2, 0.3];

fn targets(q: &[f64]) -> Vec<u16> {
    q.iter().map(|&v| rad_to_counts(v)).collect()
}

/// Connected, every joint ACTIVE.
fn active_arm(config: ArmConfig) -> ArmClient<EmuLink> {
    let mut arm = connect(EmuLink::new(config).expect("arm builds")).expect("handshake");
    arm.set_mode_and_wait(JointMode::Active, MODE_TIMEOUT)
        .expect("every joint active");
    arm
}

/// Keeps the session alive for `d` of emulated time.
fn hold(arm: &mut ArmClient<EmuLink>, d: Duration) -> Result<(), ClientError> {
    let end = arm.now() + d;
    while arm.now() < end {
        arm.keep_alive()?;
        arm.pump(Duration::from_millis(10))?;
    }
    Ok(())
}

fn link(arm: &ArmClient<EmuLink>) -> &EmuLink {
    arm.transport()
}

/// Encoder angle of joint `i` in the arm (true physics, counts).
fn physics_counts(arm: &ArmClient<EmuLink>, i: usize) -> i32 {
    counts_of(link(arm).arm.joint(i).expect("joint").physics.angle_rad())
}

fn brake_holding(arm: &ArmClient<EmuLink>, i: usize) -> bool {
    link(arm)
        .arm
        .joint(i)
        .expect("joint")
        .physics
        .snapshot()
        .brake_holding
}

/// Emulated (START condition, end after STOP) times, ns, of the first START
/// general call for `move_id`.
fn start_ns(arm: &ArmClient<EmuLink>, move_id: u8) -> Option<(u64, u64)> {
    link(arm)
        .arm
        .bus()
        .log()
        .iter()
        .find(|t| t.address == 0 && t.written().starts_with(&[opcode::START, move_id]))
        .map(|t| (t.start_ns, t.end_ns))
}

/// Each joint's angle reported by the master (`GetStatus`), counts.
fn reported_counts(arm: &mut ArmClient<EmuLink>) -> Vec<i32> {
    arm.status()
        .expect("status")
        .iter()
        .map(|r| i32::from(r.latched.expect("answering").angle_counts as i16))
        .collect()
}

#[test]
fn synchronised_six_joint_move_arrives_on_time_and_on_target() {
    let mut arm = active_arm(fast_config(6, 21));
    arm.transport_mut().arm.bus_mut().set_log_capacity(1 << 20);
    arm.transport_mut().clear_traces();
    // 10 us trace resolution = the physics step.
    arm.transport_mut().chunk = Duration::from_micros(10);
    let t_ms = 2000u16;
    arm.start_move(5, t_ms, &targets(&Q_RAD))
        .expect("move accepted");
    arm.wait_move_done(5, Duration::from_secs(7))
        .expect("MoveDone");
    let (start_begin, start) = start_ns(&arm, 5).expect("START on the bus");
    let t_ns = u64::from(t_ms) * 1_000_000;
    let traces = link(&arm).traces().to_vec();
    let mut ends = Vec::new();
    for (i, t) in traces.iter().enumerate() {
        assert_eq!(t.entered(JointState::Moving), 1, "joint {i} moved once");
        let moving_at = t
            .transitions
            .iter()
            .find(|(_, s)| *s == JointState::Moving)
            .map(|(at, _)| *at)
            .expect("moved");
        // Every joint starts with START (its STOP condition, seen at the
        // next 10 us step) ...
        assert!(
            moving_at >= start_begin && moving_at <= start + STEP_NS,
            "joint {i} started {} ns after START ended",
            moving_at as i64 - start as i64
        );
        // ... and makes its last microstep T later.
        ends.push(t.last_step_ns.expect("stepped"));
    }
    let offsets_us: Vec<i64> = ends
        .iter()
        .map(|&e| (e as i64 - (start_begin + t_ns) as i64) / 1000)
        .collect();
    println!(
        "last microstep - (START condition + T), us: {offsets_us:?}; START on the wire for {} us",
        (start - start_begin) / 1000
    );
    for (i, &end) in ends.iter().enumerate() {
        // T after the START general call (while it was on the wire), to
        // within one step period.
        assert!(
            end + STEP_NS >= start_begin + t_ns && end <= start + t_ns + STEP_NS,
            "joint {i}: last step {} us from START + T",
            offsets_us[i]
        );
    }
    let spread = ends.iter().max().unwrap_or(&0) - ends.iter().min().unwrap_or(&0);
    assert!(spread <= STEP_NS, "joints end {spread} ns apart");
    // On target: the encoder (reported by the master) and the true angle.
    let got = reported_counts(&mut arm);
    for (i, (&q, &g)) in Q_RAD.iter().zip(&got).enumerate() {
        let want = counts_of(q);
        assert!((g - want).abs() <= 3, "joint {i}: reported {g} vs {want}");
        let truth = physics_counts(&arm, i);
        assert!(
            (truth - want).abs() <= 3,
            "joint {i}: true {truth} vs {want}"
        );
        let snap = link(&arm).arm.joint(i).expect("joint").physics.snapshot();
        assert_eq!(snap.missed_usteps, 0, "joint {i}");
    }
    arm.set_mode_and_wait(JointMode::Locked, MODE_TIMEOUT)
        .expect("locks");
    for i in 0..6 {
        assert!(brake_holding(&arm, i), "joint {i} locked");
    }
}

#[test]
fn passive_mode_lets_a_scripted_hand_move_a_joint_and_telemetry_follows() {
    let config = fast_config(6, 22);
    let mut arm = connect(EmuLink::new(config).expect("arm")).expect("handshake");
    arm.set_mode_and_wait(JointMode::Passive, MODE_TIMEOUT)
        .expect("passive");
    arm.transport_mut()
        .arm
        .joint_mut(3)
        .expect("joint")
        .physics
        .set_hand(Some(Box::new(|_| Some(HandAction::Angle(-0.4)))));
    hold(&mut arm, Duration::from_millis(1500)).expect("session alive");
    let sample = arm.latest_sample().expect("telemetry");
    let seen = i32::from(sample.angles_counts[3] as i16);
    assert!((seen - counts_of(-0.4)).abs() <= 2, "telemetry {seen}");
    let reported = reported_counts(&mut arm);
    assert!(
        (reported[3] - counts_of(-0.4)).abs() <= 2,
        "status {reported:?}"
    );
    for i in [0, 1, 2, 4, 5] {
        assert!(reported[i].abs() <= 2, "joint {i} stayed put: {reported:?}");
    }
    // The stepper never moved: the hand did it.
    let snap = link(&arm).arm.joint(3).expect("joint").physics.snapshot();
    assert_eq!(snap.driver_usteps, 0);
    assert!(arm.stats().samples > 1000, "{:?}", arm.stats());
}

#[test]
fn bus_bit_errors_and_naks_are_retried_and_the_move_arrives_once() {
    let mut config = fast_config(6, 23);
    config.apply_fault_spec("bus-bit-error=2e-4").expect("spec");
    config.apply_fault_spec("bus-nak=0.005").expect("spec");
    let mut arm = active_arm(config);
    arm.transport_mut().clear_traces();
    arm.start_move(3, 2000, &targets(&Q_RAD))
        .expect("move accepted");
    arm.wait_move_done(3, Duration::from_secs(7))
        .expect("MoveDone");
    let got = reported_counts(&mut arm);
    for (i, (&q, &g)) in Q_RAD.iter().zip(&got).enumerate() {
        assert!((g - counts_of(q)).abs() <= 3, "joint {i}: {g}");
        assert_eq!(
            link(&arm).traces()[i].entered(JointState::Moving),
            1,
            "joint {i} executed the move once"
        );
    }
    let bus = link(&arm).arm.bus().stats();
    assert!(
        bus.injected_bit_flips > 0 && bus.injected_naks > 0,
        "{bus:?}"
    );
    // Corrupted frames were refused by PEC, not acted on: no joint faulted.
    for i in 0..6 {
        let j = &link(&arm).arm.joint(i).expect("joint").core.0;
        assert_eq!(j.fault(), FaultCode::None, "joint {i}");
    }
}

#[test]
fn a_joint_that_stops_answering_stops_the_arm_and_is_reported() {
    let mut arm = active_arm(fast_config(6, 24));
    arm.start_move(4, 2000, &targets(&Q_RAD))
        .expect("move accepted");
    hold(&mut arm, Duration::from_millis(500)).expect("moving");
    let now = link(&arm).arm.bus().now_ns();
    arm.transport_mut()
        .arm
        .bus_mut()
        .faults_mut()
        .silent
        .push(SilentTarget {
            address: 0x22,
            from_ns: now,
        });
    let err = arm
        .wait_move_done(4, Duration::from_secs(5))
        .expect_err("the move cannot complete");
    assert!(
        matches!(err, ClientError::Fault { joint: 2, code } if code == navi_master::motion::FAULT_NOT_ANSWERING),
        "{err}"
    );
    assert!(err.to_string().contains("joint 3"), "{err}");
    // The healthy joints were stopped short of their targets ...
    hold(&mut arm, Duration::from_millis(300)).expect("alive");
    for i in [0, 1, 3, 4, 5] {
        let s = link(&arm).arm.joint(i).expect("joint").core.0.joint_state();
        assert!(!matches!(s, JointState::Moving), "joint {i} {s:?}");
        let at = physics_counts(&arm, i);
        assert!(
            (at - counts_of(Q_RAD[i])).abs() > 100,
            "joint {i} stopped at {at}"
        );
    }
    // ... and the silent joint, hearing nothing, trips its own bus watchdog
    // and locks its brake.
    hold(&mut arm, Duration::from_millis(2000)).expect("alive");
    let silent = &link(&arm).arm.joint(2).expect("joint").core.0;
    assert_eq!(silent.joint_state(), JointState::Faulted);
    assert!(brake_holding(&arm, 2));
    assert!(!silent.stepper_enabled(), "brake locked: stepper off");
    // A mode change for every joint is refused, naming the lost one ...
    let healthy = [0, 1, 3, 4, 5];
    let state_of = |arm: &ArmClient<EmuLink>, i: usize| {
        let j = &link(arm).arm.joint(i).expect("joint").core.0;
        (j.joint_state(), brake_holding(arm, i))
    };
    let before: Vec<_> = healthy.iter().map(|&i| state_of(&arm, i)).collect();
    let err = arm
        .set_mode_and_wait(JointMode::Locked, Duration::from_secs(3))
        .expect_err("joint 3 is lost");
    assert!(
        matches!(
            err,
            ClientError::Refused {
                joint: Some(2),
                code: ErrorCode::JointMissing | ErrorCode::BusError,
                ..
            }
        ),
        "{err}"
    );
    hold(&mut arm, Duration::from_millis(1500)).expect("alive");
    // ... and no healthy joint is left half-way, faulted or E-stopped: each
    // is as it was, or locked with its stepper off (the master locks
    // whatever answers, locking being the safe direction).
    for (k, &i) in healthy.iter().enumerate() {
        let j = &link(&arm).arm.joint(i).expect("joint").core.0;
        assert_eq!(j.fault(), FaultCode::None, "joint {i}");
        let now = state_of(&arm, i);
        assert!(
            now == before[k] || (now == (JointState::Locked, true) && !j.stepper_enabled()),
            "joint {i}: {:?} -> {now:?}",
            before[k]
        );
    }
}

#[test]
fn a_stalled_motor_faults_with_following_error_and_stops_the_move() {
    let mut arm = active_arm(fast_config(6, 25));
    let now = link(&arm).arm.now_ns();
    arm.transport_mut()
        .arm
        .joint_mut(1)
        .expect("joint")
        .physics
        .set_faults(JointFaults {
            stall_from_ns: Some(now + 300_000_000),
            ..JointFaults::default()
        });
    arm.start_move(6, 2000, &targets(&Q_RAD))
        .expect("move accepted");
    let err = arm
        .wait_move_done(6, Duration::from_secs(5))
        .expect_err("stalled");
    assert!(
        matches!(
            err,
            ClientError::Fault {
                joint: 1,
                code: FaultCode::FollowingError
            }
        ),
        "{err}"
    );
    hold(&mut arm, Duration::from_millis(1500)).expect("alive");
    assert!(brake_holding(&arm, 1), "the faulted joint locks its brake");
    let j = &link(&arm).arm.joint(1).expect("joint").core.0;
    assert!(!j.stepper_enabled(), "brake locked: stepper off");
    for i in [0, 2, 3, 4, 5] {
        let at = physics_counts(&arm, i);
        assert!(
            (at - counts_of(Q_RAD[i])).abs() > 100,
            "joint {i} stopped at {at}"
        );
    }
    // A new move is refused while the fault is latched, naming the joint.
    let err = arm
        .start_move(7, 2000, &targets(&[0.0; 6]))
        .expect_err("refused");
    assert!(matches!(err, ClientError::Refused { .. }), "{err}");
    // The host's way out: ESTOP, then every brake reports locked.
    let reports = arm.estop_and_wait(MODE_TIMEOUT).expect("every brake locks");
    assert_eq!(reports.len(), 6);
    for i in 0..6 {
        assert!(brake_holding(&arm, i), "joint {i} locked");
    }
}

#[test]
fn a_brake_that_never_reaches_its_threshold_faults_with_brake_timeout() {
    let mut config = fast_config(6, 26);
    config.apply_fault_spec("weak-brake=4").expect("spec");
    // Releasing needs no current threshold; locking does (the shoes meet
    // the drum and the current rises to the threshold).
    let mut arm = active_arm(config);
    let err = arm
        .set_mode_and_wait(JointMode::Locked, MODE_TIMEOUT)
        .expect_err("brake cannot lock");
    assert!(
        matches!(
            err,
            ClientError::Fault {
                joint: 4,
                code: FaultCode::BrakeTimeout
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("joint 5"), "{err}");
    let j = &link(&arm).arm.joint(4).expect("joint").core.0;
    assert_eq!(j.joint_state(), JointState::Faulted);
    assert!(!j.motion_permitted(), "no motion while faulted");
    // The brake cannot hold: the coupled stepper keeps its holding torque
    // (a surgical arm must not fall), but never steps.
    assert!(j.stepper_enabled(), "keeps holding without a brake");
    let before = link(&arm).arm.joint(4).expect("joint").physics.snapshot();
    hold(&mut arm, Duration::from_millis(1000)).expect("alive");
    let snap = link(&arm).arm.joint(4).expect("joint").physics.snapshot();
    assert_eq!(
        snap.driver_usteps, before.driver_usteps,
        "not a step while faulted"
    );
    // The weak brake still clamps the drum (below the firmware's current
    // threshold, above the 2 N*m gravity load), and the joint stays put.
    assert!(brake_holding(&arm, 4), "weak brake holds the load");
    assert_eq!(
        counts_of(snap.angle_rad),
        counts_of(before.angle_rad),
        "the joint stayed where it stopped"
    );
    for i in [0, 1, 2, 3, 5] {
        assert!(brake_holding(&arm, i), "joint {i} locked");
    }
}

#[test]
fn a_clutch_that_never_reaches_its_threshold_faults_and_keeps_the_brake_locked() {
    let mut config = fast_config(6, 31);
    config.apply_fault_spec("weak-clutch=2").expect("spec");
    let mut arm = connect(EmuLink::new(config).expect("arm")).expect("handshake");
    let err = arm
        .set_mode_and_wait(JointMode::Active, MODE_TIMEOUT)
        .expect_err("clutch cannot lock");
    // The fault names the unit that failed (issue 9 #6).
    assert!(
        matches!(
            err,
            ClientError::Fault {
                joint: 2,
                code: FaultCode::ClutchTimeout
            }
        ),
        "{err}"
    );
    hold(&mut arm, Duration::from_millis(1500)).expect("alive");
    assert!(brake_holding(&arm, 2), "the fault locks the brake again");
    let j = &link(&arm).arm.joint(2).expect("joint").core.0;
    assert!(!j.motion_permitted(), "no motion while faulted");
    assert!(!j.stepper_enabled(), "brake locked: stepper off");
}

/// A glitch far off is refused by the jump check (three in a row fault the
/// joint); one within the jump limit looks like a real deviation, and only
/// faults (following error) if it persists for
/// `JointConfig::FOLLOWING_ERROR_SAMPLES` polls. Either way: on target, or a named fault with
/// the brake locked and the arm stopped; never a wrong arrival.
fn glitch_outcome(seed: u64, rate: &str) -> Result<(), (u8, FaultCode)> {
    let mut config = fast_config(6, seed);
    config
        .apply_fault_spec(&format!("encoder-glitch=0:{rate}"))
        .expect("spec");
    let mut arm = connect(EmuLink::new(config).expect("arm")).expect("handshake");
    let outcome = arm
        .set_mode_and_wait(JointMode::Active, MODE_TIMEOUT)
        .and_then(|_| arm.start_move(8, 2000, &targets(&Q_RAD)))
        .and_then(|_| arm.wait_move_done(8, Duration::from_secs(7)));
    match outcome {
        Ok(()) => {
            for (i, &q) in Q_RAD.iter().enumerate() {
                let truth = physics_counts(&arm, i);
                assert!((truth - counts_of(q)).abs() <= 3, "joint {i} at {truth}");
            }
            Ok(())
        }
        Err(ClientError::Fault { joint, code }) => {
            assert_eq!(joint, 0, "the glitching joint is named");
            hold(&mut arm, Duration::from_millis(1500)).expect("alive");
            assert!(brake_holding(&arm, 0));
            let j = &link(&arm).arm.joint(0).expect("joint").core.0;
            assert!(!j.stepper_enabled(), "brake locked: stepper off");
            for i in 0..6 {
                let s = link(&arm).arm.joint(i).expect("joint").core.0.joint_state();
                assert_ne!(s, JointState::Moving, "joint {i} stopped");
            }
            Err((joint, code))
        }
        Err(e) => panic!("unexpected outcome: {e}"),
    }
}

#[test]
fn encoder_glitches_end_on_target_or_in_a_named_fault() {
    // Rare glitches: seed 27 happens to see only far-off ones.
    let rare = glitch_outcome(27, "0.0002");
    assert_eq!(rare, Ok(()), "rate 2e-4: far-off glitches are refused");
    // 1 %: isolated glitches, near or far, are ridden out (a following
    // error must persist for JointConfig::FOLLOWING_ERROR_SAMPLES polls).
    for seed in [27, 32, 33] {
        let one_percent = glitch_outcome(seed, "0.01");
        assert_eq!(one_percent, Ok(()), "seed {seed}: rate 0.01");
    }
    // Frequent glitches: three in a row fault the encoder (or, rarer,
    // persist as a following error).
    let frequent = glitch_outcome(27, "0.05");
    println!("rate 0.05: {frequent:?}");
    assert!(
        matches!(
            frequent,
            Err((
                0,
                FaultCode::FollowingError | FaultCode::EncoderJump | FaultCode::EncoderError
            ))
        ),
        "{frequent:?}"
    );
}

#[test]
fn a_failing_encoder_faults_the_joint_and_the_host_is_told() {
    let mut arm = active_arm(fast_config(6, 28));
    arm.start_move(9, 2000, &targets(&Q_RAD))
        .expect("move accepted");
    hold(&mut arm, Duration::from_millis(400)).expect("moving");
    let now = link(&arm).arm.now_ns();
    arm.transport_mut()
        .arm
        .joint_mut(5)
        .expect("joint")
        .physics
        .set_faults(JointFaults {
            encoder_error_from_ns: Some(now),
            ..JointFaults::default()
        });
    let err = arm
        .wait_move_done(9, Duration::from_secs(5))
        .expect_err("encoder failed");
    assert!(
        matches!(
            err,
            ClientError::Fault {
                joint: 5,
                code: FaultCode::EncoderError
            }
        ),
        "{err}"
    );
    hold(&mut arm, Duration::from_millis(1500)).expect("alive");
    assert!(brake_holding(&arm, 5));
    let j = &link(&arm).arm.joint(5).expect("joint").core.0;
    assert!(!j.stepper_enabled(), "brake locked: stepper off");
    for i in 0..5 {
        let s = link(&arm).arm.joint(i).expect("joint").core.0.joint_state();
        assert_ne!(s, JointState::Moving, "joint {i} stopped");
    }
}

#[test]
fn link_garbage_and_dropped_bytes_are_retransmitted_never_executed_twice() {
    let mut config = fast_config(6, 29);
    for spec in ["link-garbage=0.002", "link-drop=0.002"] {
        config.apply_fault_spec(spec).expect("spec");
    }
    let mut arm = active_arm(config);
    arm.transport_mut().clear_traces();
    // Several moves, each one acknowledged despite the noise.
    for (k, scale) in [1.0, -0.5, 0.25].iter().enumerate() {
        let q: Vec<f64> = Q_RAD.iter().map(|v| v * scale).collect();
        let id = 20 + k as u8;
        arm.start_move(id, 2000, &targets(&q))
            .expect("move accepted");
        arm.wait_move_done(id, Duration::from_secs(6))
            .expect("MoveDone");
        for (i, &v) in q.iter().enumerate() {
            let at = physics_counts(&arm, i);
            assert!(
                (at - counts_of(v)).abs() <= 3,
                "move {id} joint {i} at {at}"
            );
        }
    }
    for (i, t) in link(&arm).traces().iter().enumerate() {
        assert_eq!(
            t.entered(JointState::Moving),
            3,
            "joint {i}: one run per move"
        );
    }
    let stats = arm.stats();
    let emu = link(&arm).stats();
    assert!(emu.dropped > 0 && emu.garbage > 0, "{emu:?}");
    // Damage is seen (counted), not silently swallowed.
    assert!(stats.bad_frames > 0, "{stats:?}");
    let master = link(&arm).arm.master().master.stats();
    assert!(
        stats.retransmits > 0 || master.naks > 0,
        "client {stats:?} master {master:?}"
    );
}

#[test]
fn a_host_that_disappears_trips_the_watchdog_and_is_told_on_reconnect() {
    let mut arm = active_arm(fast_config(6, 30));
    arm.start_move(11, 3000, &targets(&Q_RAD))
        .expect("move accepted");
    hold(&mut arm, Duration::from_millis(500)).expect("moving");
    // Cable pulled: the host is gone, the arm runs alone.
    let mut link = arm.into_transport();
    link.set_unplugged(true);
    link.run_for(Duration::from_millis(1500)).expect("runs");
    let m = link.arm.master().master.stats();
    assert_eq!(m.watchdog_trips, 1, "{m:?}");
    for (i, &q) in Q_RAD.iter().enumerate() {
        let node = link.arm.joint(i).expect("joint");
        assert!(node.physics.snapshot().brake_holding, "joint {i} locked");
        assert!(!node.core.0.stepper_enabled(), "joint {i} stepper off");
        assert_ne!(node.core.0.joint_state(), JointState::Moving);
        let at = counts_of(node.physics.angle_rad());
        assert!(
            (at - counts_of(q)).abs() > 100,
            "joint {i} stopped short at {at}"
        );
    }
    // Plugged back: a new session learns what happened.
    link.set_unplugged(false);
    let mut arm = connect(link).expect("reconnect");
    let _ = arm.status().expect("status");
    let events = arm.take_events();
    assert!(
        events
            .iter()
            .any(|e| matches!(e, MasterToHost::WatchdogTripped { .. })),
        "{events:?}"
    );
}

#[test]
fn an_idle_session_after_power_up_never_trips_the_watchdog() {
    // Power-up: every joint runs its lock cycle, so no brake stays Unknown
    // (which the master treats as released).
    let mut arm = connect(EmuLink::new(fast_config(6, 34)).expect("arm")).expect("handshake");
    hold(&mut arm, Duration::from_millis(2000)).expect("session alive");
    for r in arm.status().expect("status") {
        let s = r.status.expect("answering");
        assert_eq!(s.brake, navi_protocol::i2c::BrakeState::Locked, "{r:?}");
        assert_eq!(s.clutch, navi_protocol::i2c::BrakeState::Locked, "{r:?}");
    }
    // No heartbeats at all, everything locked: nothing to guard.
    let mut link = arm.into_transport();
    link.set_unplugged(true);
    link.run_for(Duration::from_millis(2000)).expect("runs");
    let m = link.arm.master().master.stats();
    assert_eq!(m.watchdog_trips, 0, "{m:?}");
    for i in 0..6 {
        let node = link.arm.joint(i).expect("joint");
        assert!(node.physics.snapshot().brake_holding, "joint {i} locked");
        assert_eq!(node.core.0.fault(), FaultCode::None, "joint {i}");
        assert!(!node.core.0.stepper_enabled(), "joint {i} stepper off");
    }
}

/// Joint `i`'s latched fault and whether it is safe: not moving, brake
/// holding, stepper off (the brake carries the load).
fn assert_stopped_and_locked(arm: &ArmClient<EmuLink>, i: usize) {
    let j = &link(arm).arm.joint(i).expect("joint").core.0;
    assert_ne!(j.joint_state(), JointState::Moving, "joint {i} stopped");
    assert!(!j.motion_permitted(), "joint {i}: no motion while faulted");
    assert!(brake_holding(arm, i), "joint {i} brake locked");
    assert!(!j.stepper_enabled(), "joint {i}: brake locked, stepper off");
}

#[test]
fn a_reversed_motor_faults_on_its_first_move() {
    // Joint 3 (index 2) wired with one coil pair swapped: every step turns
    // it the other way, so the encoder runs away from the plan.
    let mut config = fast_config(6, 35);
    config.apply_fault_spec("reversed-motor=2").expect("spec");
    let mut arm = active_arm(config);
    let before = physics_counts(&arm, 2);
    arm.start_move(12, 2000, &targets(&Q_RAD))
        .expect("move accepted");
    let err = arm
        .wait_move_done(12, Duration::from_secs(5))
        .expect_err("the reversed joint cannot follow");
    // The encoder moves against the commanded direction: WrongDirection,
    // before the following error could trip.
    assert!(
        matches!(
            err,
            ClientError::Fault {
                joint: 2,
                code: FaultCode::WrongDirection
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("joint 3"), "{err}");
    hold(&mut arm, Duration::from_millis(1500)).expect("alive");
    assert_stopped_and_locked(&arm, 2);
    let at = physics_counts(&arm, 2);
    // It went the wrong way (target +0.4 rad), and not far: the fault
    // stopped it within a few following-error windows.
    println!(
        "reversed motor: {err}; joint 3 moved {} counts (target +{}) before the fault locked it",
        at - before,
        counts_of(Q_RAD[2])
    );
    assert!(at < before, "moved against the plan: {before} -> {at}");
    assert!(before - at <= 400, "ran away {} counts", before - at);
    // The healthy joints were stopped short of their targets too.
    for i in [0, 1, 3, 4, 5] {
        let s = link(&arm).arm.joint(i).expect("joint").core.0.joint_state();
        assert_ne!(s, JointState::Moving, "joint {i} {s:?}");
        assert!(
            (physics_counts(&arm, i) - counts_of(Q_RAD[i])).abs() > 100,
            "joint {i} stopped short"
        );
    }
}

#[test]
fn the_estop_button_during_a_move_stops_and_locks_every_joint() {
    let mut arm = active_arm(fast_config(6, 36));
    // Keep the whole bus log: the ESTOP is looked up after 1.5 s.
    arm.transport_mut().arm.bus_mut().set_log_capacity(1 << 20);
    arm.start_move(13, 3000, &targets(&Q_RAD))
        .expect("move accepted");
    hold(&mut arm, Duration::from_millis(500)).expect("moving");
    let pressed_ns = link(&arm).arm.now_ns();
    arm.transport_mut()
        .arm
        .master_mut()
        .set_estop_button(Some(pressed_ns));
    hold(&mut arm, Duration::from_millis(1500)).expect("alive");
    // The master sent ESTOP itself, within about a bus cycle of the press
    // (debounce plus the transaction under way).
    let estop_ns = link(&arm)
        .arm
        .bus()
        .log()
        .iter()
        .find(|t| {
            t.address == 0
                && t.start_ns >= pressed_ns
                && t.written().first() == Some(&opcode::ESTOP)
        })
        .map(|t| t.end_ns)
        .expect("ESTOP general call on the bus");
    let after_us = (estop_ns - pressed_ns) / 1000;
    println!("E-stop button: ESTOP on the bus {after_us} us after the press");
    assert!(after_us <= 2_000, "ESTOP {after_us} us after the press");
    // The host was told: the button, then the joints' faults.
    let events = arm.take_events();
    assert!(
        events
            .iter()
            .any(|e| matches!(e, MasterToHost::EstopInput { pressed: true, .. })),
        "{events:?}"
    );
    assert!(
        !events
            .iter()
            .any(|e| matches!(e, MasterToHost::MoveDone { move_id: 13 })),
        "{events:?}"
    );
    for (i, &q) in Q_RAD.iter().enumerate() {
        assert_stopped_and_locked(&arm, i);
        let j = &link(&arm).arm.joint(i).expect("joint").core.0;
        assert_eq!(j.fault(), FaultCode::Estop, "joint {i}");
        assert!(
            (physics_counts(&arm, i) - counts_of(q)).abs() > 100,
            "joint {i} stopped short"
        );
    }
    // While it stays pressed, motion is refused and changes nothing.
    let err = arm
        .start_move(14, 2000, &targets(&[0.0; 6]))
        .expect_err("refused while pressed");
    assert!(matches!(err, ClientError::Refused { .. }), "{err}");
    for i in 0..6 {
        assert!(brake_holding(&arm, i), "joint {i} still locked");
    }
}

/// Where the overload of [`overload_outcome`] is applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum OverloadAt {
    /// Standing still in Active mode, no move.
    Idle,
    /// Just before a move is sent.
    BeforeMove,
    /// 500 ms into a 2 s move.
    DuringMove,
}

/// What happened to the overloaded joint (index 1). Sag = how far the
/// joint moved against what its step generator commanded since the
/// overload (for the idle case: how far it moved), counts.
#[derive(Debug)]
struct OverloadOutcome {
    code: FaultCode,
    /// Sag when the host got the fault report.
    sag_at_fault_counts: i32,
    /// Sag once the brake held (the joint keeps sagging while it locks).
    sag_locked_counts: i32,
    /// Emulated time from the overload to the fault report, and on to the
    /// brake holding, ms.
    fault_after_ms: u64,
    locked_after_ms: u64,
}

/// Joint `j`'s true angle and step-generator position, counts.
fn angle_and_commanded(arm: &ArmClient<EmuLink>, j: usize) -> (i32, i32) {
    let node = link(arm).arm.joint(j).expect("joint");
    let usteps = i64::from(node.core.0.step_position_usteps());
    let counts_per_ustep = f64::from(navi_protocol::ENCODER_COUNTS_PER_REV)
        / navi_hil::physics::DriveParams::DEFAULT.usteps_per_joint_rev();
    (
        physics_counts(arm, j),
        (usteps as f64 * counts_per_ustep).round() as i32,
    )
}

/// 13 N*m extra load on joint 2 (index 1): with gravity 2 N*m above the
/// stepper's 14 N*m at the joint, below the clutch's 20 N*m, so the clutch
/// stays coupled and the rotor is back-driven: the joint sags (issue 18).
fn overload_outcome(seed: u64, at: OverloadAt) -> OverloadOutcome {
    const J: usize = 1;
    let mut arm = active_arm(fast_config(6, seed));
    hold(&mut arm, Duration::from_millis(200)).expect("alive");
    let overload = |arm: &mut ArmClient<EmuLink>| {
        let now = link(arm).arm.now_ns();
        arm.transport_mut()
            .arm
            .joint_mut(J)
            .expect("joint")
            .physics
            .set_faults(JointFaults {
                overload_from_ns: Some((now, 13.0)),
                ..JointFaults::default()
            });
        (now, angle_and_commanded(arm, J))
    };
    let (t0, (q0, c0)) = match at {
        OverloadAt::Idle => overload(&mut arm),
        OverloadAt::BeforeMove => {
            let s = overload(&mut arm);
            arm.start_move(15, 2000, &targets(&Q_RAD))
                .expect("move accepted");
            s
        }
        OverloadAt::DuringMove => {
            arm.start_move(15, 2000, &targets(&Q_RAD))
                .expect("move accepted");
            hold(&mut arm, Duration::from_millis(500)).expect("moving");
            overload(&mut arm)
        }
    };
    let sag = |arm: &ArmClient<EmuLink>| {
        let (q, c) = angle_and_commanded(arm, J);
        (q - q0) - (c - c0)
    };
    let ms_since = |arm: &ArmClient<EmuLink>| (link(arm).arm.now_ns() - t0) / 1_000_000;
    // Wait (heartbeating) for the fault report, at most 2 s.
    let code = loop {
        match arm.check_events() {
            Err(ClientError::Fault { joint, code }) => {
                assert_eq!(
                    usize::from(joint),
                    J,
                    "{at:?}: the overloaded joint is named"
                );
                break code;
            }
            Err(e) => panic!("{at:?}: {e}"),
            Ok(()) => {}
        }
        let s = link(&arm).arm.joint(J).expect("joint").core.0.joint_state();
        assert!(
            ms_since(&arm) < 2000,
            "{at:?}: no fault within 2 s; joint 2 {s:?} sagged {} counts",
            sag(&arm)
        );
        arm.keep_alive().expect("alive");
        arm.pump(Duration::from_millis(1)).expect("alive");
    };
    let sag_at_fault_counts = sag(&arm);
    let fault_after_ms = ms_since(&arm);
    while !brake_holding(&arm, J) && ms_since(&arm) < fault_after_ms + 3000 {
        arm.keep_alive().expect("alive");
        arm.pump(Duration::from_millis(1)).expect("alive");
    }
    let locked_after_ms = ms_since(&arm);
    hold(&mut arm, Duration::from_millis(500)).expect("alive");
    assert_stopped_and_locked(&arm, J);
    let sag_locked_counts = sag(&arm);
    // Locked means held: no further sag.
    hold(&mut arm, Duration::from_millis(500)).expect("alive");
    assert_eq!(sag(&arm), sag_locked_counts, "{at:?}: the brake holds");
    for i in 0..6 {
        let s = link(&arm).arm.joint(i).expect("joint").core.0.joint_state();
        assert_ne!(s, JointState::Moving, "{at:?}: joint {i} stopped");
    }
    let o = OverloadOutcome {
        code,
        sag_at_fault_counts,
        sag_locked_counts,
        fault_after_ms,
        locked_after_ms,
    };
    println!("overload {at:?}: {o:?}");
    // The brake's lock travel (about 1 s from released) bounds the sag time.
    assert!(
        o.locked_after_ms - o.fault_after_ms <= 1300,
        "{at:?}: brake held {} ms after the fault",
        o.locked_after_ms - o.fault_after_ms
    );
    o
}

/// Largest sag until the brake holds: what the fault detection allowed
/// plus the back-driven rotor's slip speed (0.2 rad/s, ~2100 counts/s)
/// for the brake's lock travel (about 1 s from released), with 20 %
/// margin. The lock travel dominates: a joint overloaded beyond its
/// stepper falls about 11 deg before a released brake can catch it.
fn max_sag_counts(o: &OverloadOutcome) -> i32 {
    let slip_counts_per_s = navi_hil::physics::DriveParams::DEFAULT.slip_speed_joint_rad_s
        / std::f64::consts::TAU
        * f64::from(navi_protocol::ENCODER_COUNTS_PER_REV);
    o.sag_at_fault_counts.abs() + (1.2 * slip_counts_per_s) as i32
}

#[test]
fn an_overloaded_joint_standing_still_faults_with_hold_error() {
    let o = overload_outcome(37, OverloadAt::Idle);
    assert_eq!(o.code, FaultCode::HoldError, "{o:?}");
    // Hold tolerance (45 counts) for the hold time (20 ms), plus the
    // slip during that time and the report's way to the host.
    assert!(o.sag_at_fault_counts.abs() <= 200, "{o:?}");
    assert!(o.sag_locked_counts.abs() <= max_sag_counts(&o), "{o:?}");
}

#[test]
fn an_overload_applied_before_a_move_faults_the_joint() {
    let o = overload_outcome(38, OverloadAt::BeforeMove);
    // Before the move starts the hold supervision (HoldError) sees the sag,
    // once it runs the following error does (91 counts for 3 polls).
    assert!(
        matches!(o.code, FaultCode::HoldError | FaultCode::FollowingError),
        "{o:?}"
    );
    assert!(o.sag_at_fault_counts.abs() <= 200, "{o:?}");
    assert!(o.sag_locked_counts.abs() <= max_sag_counts(&o), "{o:?}");
}

#[test]
fn an_overload_applied_during_a_move_faults_the_joint() {
    let o = overload_outcome(39, OverloadAt::DuringMove);
    assert!(
        matches!(o.code, FaultCode::HoldError | FaultCode::FollowingError),
        "{o:?}"
    );
    assert!(o.sag_at_fault_counts.abs() <= 200, "{o:?}");
    assert!(o.sag_locked_counts.abs() <= max_sag_counts(&o), "{o:?}");
}

/// `navi calibrate-brake` from the locked arm (the bring-up step): each unit
/// is released while the other holds the shaft, locked again recording the
/// current, and its threshold stored; no fault, the arm locked after.
#[test]
fn calibrating_brake_and_clutch_from_the_locked_arm_sets_their_thresholds() {
    use navi_protocol::i2c::BrakeUnit;
    use navi_protocol::link::HostToMaster;
    let mut arm = connect(EmuLink::new(fast_config(6, 47)).expect("arm")).expect("handshake");
    hold(&mut arm, Duration::from_millis(1500)).expect("alive");
    let before = *link(&arm).arm.joint(2).expect("joint").core.0.config();
    for unit in [BrakeUnit::Brake, BrakeUnit::Clutch] {
        arm.request_ack(
            "CalibrateBrake",
            &HostToMaster::CalibrateBrake { joint: 2, unit },
        )
        .unwrap_or_else(|e| panic!("{unit:?}: {e}"));
        hold(&mut arm, Duration::from_millis(3000)).expect("alive");
        let j = &link(&arm).arm.joint(2).expect("joint").core.0;
        assert_eq!(j.fault(), FaultCode::None, "{unit:?}");
        assert_eq!(j.joint_state(), JointState::Locked, "{unit:?}");
        assert!(brake_holding(&arm, 2), "{unit:?}: brake holds after");
    }
    let after = *link(&arm).arm.joint(2).expect("joint").core.0.config();
    for i in 0..2 {
        let t = after.brakes[i].threshold_ma;
        assert_ne!(t, before.brakes[i].threshold_ma, "unit {i} calibrated");
        assert!((100..=1500).contains(&t), "unit {i}: {t} mA");
    }
}
