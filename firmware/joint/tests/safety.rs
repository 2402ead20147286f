//! Safety behaviour of the whole controller on the simulated joint: when a
//! brake lock is believed, what every fault leaves the joint in, the floors
//! and ceilings of the configuration, the encoder's stuck-line and jump
//! checks, hold supervision, wrong direction, duplicate SET_MODE, the
//! watchdog's timing and SAVE_CONFIG's gate (issues 9, 10 and 18).

mod common;

use common::{PinId, Rig};
use navi_joint::brake::BrakeState;
use navi_joint::config::JointConfig;
use navi_joint::controller::State;
use navi_protocol::i2c::{
    BrakeState as WireBrakeState, BrakeUnit, CommandReply, CommandResult, ConfigItem, FaultCode,
    GeneralCall, JointCommand, JointMode, JointReply, JointState, RejectReason,
};

const CLUTCH: usize = 0;
const BRAKE: usize = 1;

fn result(r: JointReply) -> CommandResult {
    match r {
        JointReply::Command(CommandReply { result, .. }) => result,
        other => panic!("expected a command reply, got {other:?}"),
    }
}

fn set_mode(rig: &mut Rig, mode: JointMode) -> CommandResult {
    result(rig.command(JointCommand::SetMode { mode }))
}

fn configure(rig: &mut Rig, item: ConfigItem, value: u16) -> CommandResult {
    result(rig.command(JointCommand::Configure { item, value }))
}

fn prepare(rig: &mut Rig, target: i16, ms: u16, id: u8) -> CommandResult {
    result(rig.command(JointCommand::PrepareMove {
        target_counts: target as u16,
        duration_ms: ms,
        move_id: id,
    }))
}

/// A joint powered up, then locked (boot cycle done).
fn locked_rig() -> Rig {
    let mut rig = Rig::new(JointConfig::DEFAULT);
    rig.run_until(2000, |r| r.ctrl.joint_state() == JointState::Locked)
        .expect("boot cycle ends");
    rig
}

fn active_rig() -> Rig {
    let mut rig = locked_rig();
    assert_eq!(
        set_mode(&mut rig, JointMode::Active),
        CommandResult::Accepted
    );
    rig.run_until(3000, |r| r.ctrl.joint_state() == JointState::Active)
        .expect("reaches Active");
    rig
}

fn passive_rig() -> Rig {
    let mut rig = locked_rig();
    assert_eq!(
        set_mode(&mut rig, JointMode::Passive),
        CommandResult::Accepted
    );
    rig.run_until(3000, |r| r.ctrl.joint_state() == JointState::Passive)
        .expect("reaches Passive");
    rig
}

/// No step may follow a fault, ever.
fn assert_no_more_steps(rig: &mut Rig, ms: u64) {
    let edges = rig.plant.borrow().step_edges;
    rig.run_ms(ms);
    assert_eq!(
        rig.plant.borrow().step_edges,
        edges,
        "stepped while faulted"
    );
    assert!(!rig.ctrl.motion_permitted());
}

/// The safe state with a healthy brake: locked, the stepper off.
fn assert_brake_locked_stepper_off(rig: &mut Rig) {
    rig.run_until(2000, |r| {
        r.ctrl.brake_state(BrakeUnit::Brake) == BrakeState::Locked
    })
    .expect("brake locks");
    rig.ms();
    assert!(rig.plant.borrow().units[BRAKE].locked(), "brake shoes on");
    assert!(!rig.ctrl.stepper_enabled());
    assert_eq!(rig.ctrl.status().brake, WireBrakeState::Locked);
    assert_no_more_steps(rig, 100);
}

/// The safe state with a failed brake: the clutch locked and the stepper
/// holding through it; STATUS says the brake could not.
fn assert_held_by_the_stepper(rig: &mut Rig) {
    rig.run_until(2000, |r| {
        r.ctrl.brake_state(BrakeUnit::Clutch) == BrakeState::Locked
    })
    .expect("clutch locks");
    rig.ms();
    assert!(rig.plant.borrow().units[CLUTCH].locked(), "clutch coupled");
    assert!(rig.ctrl.stepper_enabled() && rig.plant.borrow().enabled);
    let st = rig.ctrl.status();
    assert_eq!(st.brake, WireBrakeState::Fault);
    assert_eq!(st.clutch, WireBrakeState::Locked);
    assert_eq!(st.state, JointState::Faulted);
    assert_no_more_steps(rig, 100);
}

// ---- issue 10 #1: when a lock is believed -----------------------------

#[test]
fn a_one_ms_spike_during_a_lock_from_released_is_not_locked() {
    let mut rig = active_rig();
    assert_eq!(
        set_mode(&mut rig, JointMode::Locked),
        CommandResult::Accepted
    );
    // 60 ms into the 200 ms travel: one 1 ms reading of 700 mA.
    rig.run_ms(59);
    rig.plant.borrow_mut().units[BRAKE].sense_stuck_ma = Some(700);
    rig.ms();
    rig.plant.borrow_mut().units[BRAKE].sense_stuck_ma = None;
    rig.run_ms(5);
    assert!(
        matches!(
            rig.ctrl.brake_state(BrakeUnit::Brake),
            BrakeState::Locking { .. }
        ),
        "{:?}",
        rig.ctrl.brake_state(BrakeUnit::Brake)
    );
    assert_ne!(rig.ctrl.status().brake, WireBrakeState::Locked);
    let took = rig
        .run_until(2000, |r| r.ctrl.joint_state() == JointState::Locked)
        .expect("locks for real");
    // Only once the shoes are on the drum (travel 200 ms).
    assert!(
        65 + took >= u64::from(common::TRAVEL_MS),
        "locked after {took}"
    );
    assert!(rig.plant.borrow().units[BRAKE].locked());
    assert_eq!(rig.ctrl.fault(), FaultCode::None);
}

#[test]
fn a_sense_amplifier_stuck_mid_scale_faults_and_the_joint_is_held() {
    // Brake sense stuck while active: the brake is not trusted, the
    // stepper holds through the locked clutch.
    let mut rig = active_rig();
    rig.plant.borrow_mut().units[BRAKE].sense_stuck_ma = Some(800);
    let took = rig
        .run_until(20, |r| r.ctrl.joint_state() == JointState::Faulted)
        .expect("faults");
    assert!(took <= 4, "took {took} ms");
    assert_eq!(rig.ctrl.fault(), FaultCode::BrakeSenseFault);
    assert_held_by_the_stepper(&mut rig);

    // Clutch sense stuck while locked: the brake holds, stepper off.
    let mut rig = locked_rig();
    rig.plant.borrow_mut().units[CLUTCH].sense_stuck_ma = Some(800);
    rig.run_until(20, |r| r.ctrl.joint_state() == JointState::Faulted)
        .expect("faults");
    assert_eq!(rig.ctrl.fault(), FaultCode::ClutchSenseFault);
    assert_eq!(rig.ctrl.status().clutch, WireBrakeState::Fault);
    assert_brake_locked_stepper_off(&mut rig);

    // Stuck over the threshold while locking from released: the threshold
    // comes too early to be the drum.
    let mut rig = active_rig();
    rig.plant.borrow_mut().units[BRAKE].sense_stuck_ma = None;
    assert_eq!(
        set_mode(&mut rig, JointMode::Locked),
        CommandResult::Accepted
    );
    rig.run_ms(20);
    rig.plant.borrow_mut().units[BRAKE].sense_stuck_ma = Some(800);
    rig.run_until(100, |r| r.ctrl.joint_state() == JointState::Faulted)
        .expect("faults");
    assert_eq!(rig.ctrl.fault(), FaultCode::BrakeSenseFault);
    assert_ne!(rig.ctrl.status().brake, WireBrakeState::Locked);
    assert_held_by_the_stepper(&mut rig);
}

// ---- issue 10 #2 / 18 #3: every fault to a defined safe state ---------

/// Runs a locked `rig` into the brake-release phase of SET_MODE PASSIVE
/// (clutch already released, brake on its way out).
fn into_passive_brake_release(rig: &mut Rig) {
    assert_eq!(set_mode(rig, JointMode::Passive), CommandResult::Accepted);
    rig.run_until(3000, |r| {
        matches!(
            r.ctrl.brake_state(BrakeUnit::Brake),
            BrakeState::Releasing { .. }
        )
    })
    .expect("brake starts releasing");
    rig.run_ms(100);
    assert!(rig.ctrl.brake_state(BrakeUnit::Clutch) == BrakeState::Released);
    assert!(!rig.ctrl.stepper_enabled());
}

#[test]
fn over_current_during_the_passive_transition_ends_held_not_coasting() {
    let mut rig = locked_rig();
    into_passive_brake_release(&mut rig);
    rig.plant.borrow_mut().units[BRAKE].current_override = Some(1600);
    rig.run_until(10, |r| r.ctrl.joint_state() == JointState::Faulted)
        .expect("faults");
    assert_eq!(rig.ctrl.fault(), FaultCode::BrakeOverCurrent);
    // Never "clutch released, brake half, stepper off, coasting": the
    // clutch re-locks and the stepper holds through it.
    assert_held_by_the_stepper(&mut rig);
    assert_eq!(rig.plant.borrow().violations, 0);
}

#[test]
fn an_adc_failure_while_releasing_is_a_sense_fault_to_a_safe_state() {
    // Brake ADC fails during the PASSIVE brake release.
    let mut rig = locked_rig();
    into_passive_brake_release(&mut rig);
    rig.plant.borrow_mut().units[BRAKE].adc_fails = true;
    rig.run_until(10, |r| r.ctrl.joint_state() == JointState::Faulted)
        .expect("faults");
    assert_eq!(rig.ctrl.fault(), FaultCode::BrakeSenseFault);
    assert_held_by_the_stepper(&mut rig);

    // Clutch ADC fails while the clutch releases (PASSIVE from ACTIVE,
    // first step): the brake is locked and stays so.
    let mut rig = locked_rig();
    assert_eq!(
        set_mode(&mut rig, JointMode::Passive),
        CommandResult::Accepted
    );
    rig.run_ms(100);
    assert!(matches!(
        rig.ctrl.brake_state(BrakeUnit::Clutch),
        BrakeState::Releasing { .. }
    ));
    rig.plant.borrow_mut().units[CLUTCH].adc_fails = true;
    rig.run_until(10, |r| r.ctrl.joint_state() == JointState::Faulted)
        .expect("faults");
    assert_eq!(rig.ctrl.fault(), FaultCode::ClutchSenseFault);
    assert_eq!(rig.ctrl.status().clutch, WireBrakeState::Fault);
    assert_brake_locked_stepper_off(&mut rig);
}

#[test]
fn over_current_of_the_clutch_while_releasing_keeps_the_brake_locked() {
    let mut rig = locked_rig();
    assert_eq!(
        set_mode(&mut rig, JointMode::Passive),
        CommandResult::Accepted
    );
    rig.run_ms(100);
    rig.plant.borrow_mut().units[CLUTCH].current_override = Some(1600);
    rig.run_until(10, |r| r.ctrl.joint_state() == JointState::Faulted)
        .expect("faults");
    assert_eq!(rig.ctrl.fault(), FaultCode::ClutchOverCurrent);
    assert_brake_locked_stepper_off(&mut rig);
}

#[test]
fn a_brake_bridge_that_fails_while_releasing_is_internal_and_held() {
    // SET_MODE ACTIVE: clutch locked, stepper on, the brake releasing.
    let mut rig = locked_rig();
    assert_eq!(
        set_mode(&mut rig, JointMode::Active),
        CommandResult::Accepted
    );
    rig.run_until(2000, |r| {
        matches!(
            r.ctrl.brake_state(BrakeUnit::Brake),
            BrakeState::Releasing { .. }
        )
    })
    .expect("brake releasing");
    rig.run_ms(50);
    rig.plant.borrow_mut().units[BRAKE].bridge_fails = true;
    rig.run_until(10, |r| r.ctrl.joint_state() == JointState::Faulted)
        .expect("faults");
    assert_eq!(rig.ctrl.fault(), FaultCode::Internal);
    assert!(matches!(
        rig.ctrl.brake_state(BrakeUnit::Brake),
        BrakeState::Fault(navi_joint::brake::BrakeFault::Drive)
    ));
    assert_held_by_the_stepper(&mut rig);
}

#[test]
fn a_clutch_bridge_that_fails_while_locking_is_internal_and_braked() {
    let mut rig = passive_rig();
    assert_eq!(
        set_mode(&mut rig, JointMode::Active),
        CommandResult::Accepted
    );
    rig.run_ms(50);
    rig.plant.borrow_mut().units[CLUTCH].bridge_fails = true;
    rig.run_until(10, |r| r.ctrl.joint_state() == JointState::Faulted)
        .expect("faults");
    assert_eq!(rig.ctrl.fault(), FaultCode::Internal);
    assert_eq!(rig.ctrl.status().clutch, WireBrakeState::Fault);
    assert_brake_locked_stepper_off(&mut rig);
}

#[test]
fn a_failed_step_or_dir_pin_is_internal_and_locks_the_brake() {
    for pin in [PinId::Step, PinId::Dir] {
        let mut rig = active_rig();
        assert_eq!(prepare(&mut rig, 1000, 1000, 1), CommandResult::Accepted);
        rig.plant.borrow_mut().pin_fails[pin as usize] = true;
        rig.general(GeneralCall::Start { move_id: 1 });
        // DIR is written at START, STEP at the first step (the ramp's
        // first steps are some ms apart).
        rig.run_until(100, |r| r.ctrl.joint_state() == JointState::Faulted)
            .unwrap_or_else(|| panic!("{pin:?}: no fault"));
        assert_eq!(rig.ctrl.fault(), FaultCode::Internal);
        assert_brake_locked_stepper_off(&mut rig);
    }
}

#[test]
fn a_failed_enable_pin_is_internal_and_the_brake_still_locks() {
    let mut rig = active_rig();
    rig.plant.borrow_mut().pin_fails[PinId::Enable as usize] = true;
    assert_eq!(
        set_mode(&mut rig, JointMode::Locked),
        CommandResult::Accepted
    );
    rig.run_until(2000, |r| r.ctrl.joint_state() == JointState::Faulted)
        .expect("faults when ENABLE cannot be switched off");
    assert_eq!(rig.ctrl.fault(), FaultCode::Internal);
    assert_eq!(rig.ctrl.brake_state(BrakeUnit::Brake), BrakeState::Locked);
    assert!(rig.plant.borrow().units[BRAKE].locked());
    assert_no_more_steps(&mut rig, 100);
}

// ---- issue 10 #3: floors and ceilings ---------------------------------

#[test]
fn configure_watchdog_zero_is_rejected_and_changes_nothing() {
    let mut rig = locked_rig();
    let before = *rig.ctrl.config();
    assert_eq!(
        configure(&mut rig, ConfigItem::WatchdogMs, 0),
        CommandResult::Rejected {
            reason: RejectReason::OutsideLimits,
            detail: 0
        }
    );
    assert_eq!(
        configure(&mut rig, ConfigItem::WatchdogMs, 10_000),
        CommandResult::Rejected {
            reason: RejectReason::OutsideLimits,
            detail: 1
        }
    );
    for (item, value) in [
        (ConfigItem::HoldTimeMs, 0),
        (ConfigItem::HoldToleranceCounts, 0),
        (ConfigItem::FollowingErrorCounts, 0),
        (ConfigItem::PositionToleranceCounts, 0),
        (ConfigItem::BrakeThresholdMa, 10),
        (ConfigItem::ClutchThresholdMa, 10),
    ] {
        assert!(
            matches!(
                configure(&mut rig, item, value),
                CommandResult::Rejected {
                    reason: RejectReason::OutsideLimits,
                    ..
                }
            ),
            "{item:?} = {value}"
        );
    }
    assert_eq!(*rig.ctrl.config(), before);
    // The watchdog still runs: silence while active trips it.
    assert_eq!(
        set_mode(&mut rig, JointMode::Active),
        CommandResult::Accepted
    );
    rig.run_until(3000, |r| r.ctrl.joint_state() == JointState::Active)
        .unwrap();
    rig.keepalive_ms = None;
    rig.run_until(1000, |r| r.ctrl.fault() == FaultCode::Watchdog)
        .expect("watchdog trips");
}

// ---- issue 18 #4: the watchdog, bracketed -----------------------------

#[test]
fn the_watchdog_trips_after_its_period_and_within_one_poll() {
    let mut rig = active_rig();
    rig.keepalive_ms = None;
    // The last valid frame, then silence.
    rig.command(JointCommand::ReadStatus);
    let last_frame_ms = rig.now().as_us() / 1000;
    let took = rig
        .run_until(2000, |r| r.ctrl.fault() == FaultCode::Watchdog)
        .expect("trips");
    let silent_ms = rig.now().as_us() / 1000 - last_frame_ms;
    let period = u64::from(rig.cfg.watchdog_ms);
    let poll_ms = 1;
    assert!(
        silent_ms >= period,
        "tripped after {silent_ms} ms of silence"
    );
    assert!(
        silent_ms <= period + poll_ms,
        "tripped {silent_ms} ms after the last frame (period {period})"
    );
    assert_eq!(took, silent_ms);
    // One poll earlier it had not.
    let mut rig = active_rig();
    rig.keepalive_ms = None;
    rig.command(JointCommand::ReadStatus);
    rig.run_ms(period - 1);
    assert_eq!(rig.ctrl.fault(), FaultCode::None);
}

// ---- issue 10 #5: encoder ---------------------------------------------

#[test]
fn a_dead_encoder_line_faults_at_boot_and_after_clear_fault() {
    for byte in [0x00, 0xFF] {
        let mut rig = Rig::new(JointConfig::DEFAULT);
        rig.plant.borrow_mut().encoder_line_stuck = Some(byte);
        rig.run_ms(navi_joint::controller::ENCODER_ERRORS_TO_FAULT as u64);
        assert_eq!(rig.ctrl.fault(), FaultCode::EncoderStuck, "line {byte:#x}");
        assert_eq!(rig.ctrl.angle_counts(), None, "never an angle");
        rig.run_until(2000, |r| {
            r.ctrl.brake_state(BrakeUnit::Brake) == BrakeState::Locked
        })
        .expect("brake locks");
        // CLEAR_FAULT with the line still dead: no new reference from it.
        assert_eq!(
            result(rig.command(JointCommand::ClearFault)),
            CommandResult::Accepted
        );
        rig.run_ms(5);
        assert_eq!(rig.ctrl.fault(), FaultCode::EncoderStuck);
        assert_eq!(rig.ctrl.angle_counts(), None);
    }
}

#[test]
fn after_clear_fault_a_wild_sample_does_not_become_the_reference() {
    let mut rig = Rig::new(JointConfig::DEFAULT);
    rig.plant.borrow_mut().encoder_error = true;
    rig.run_until(100, |r| r.ctrl.fault() == FaultCode::EncoderError)
        .expect("faults");
    rig.run_until(2000, |r| {
        r.ctrl.brake_state(BrakeUnit::Brake) == BrakeState::Locked
    })
    .expect("locked");
    rig.plant.borrow_mut().encoder_error = false;
    // The first sample after the clear is far off; the rest are the truth.
    rig.plant.borrow_mut().glitch_counts = vec![9000];
    assert_eq!(
        result(rig.command(JointCommand::ClearFault)),
        CommandResult::Accepted
    );
    rig.run_ms(10);
    assert_eq!(rig.ctrl.fault(), FaultCode::None);
    assert_eq!(rig.ctrl.angle_counts(), Some(0));
}

#[test]
fn the_jump_limit_follows_the_poll_rate() {
    // 500 counts between two 1 ms polls is 7.6 rev/s: a jump, although
    // far below the configured ceiling (2000).
    let mut rig = active_rig();
    rig.plant.borrow_mut().glitch_counts = vec![500; 3];
    rig.run_ms(3);
    assert_eq!(rig.ctrl.fault(), FaultCode::EncoderJump);
    // A sample 100 counts on after 1 ms (1.5 rev/s... within the doubled
    // margin) is motion, not a jump.
    let mut rig = active_rig();
    rig.plant.borrow_mut().glitch_counts = vec![100];
    rig.ms();
    assert_eq!(rig.ctrl.angle_counts(), Some(100));
}

// ---- issue 18 "sag": hold supervision ---------------------------------

/// Back-drives the joint by `usteps_per_ms` and returns the ms from the
/// first poll beyond the hold tolerance to the HoldError fault.
fn sag_until_hold_error(rig: &mut Rig, usteps_per_ms: i64, from_counts: i16) -> u64 {
    let tol = i32::from(rig.cfg.limits.hold_tolerance_counts);
    rig.plant.borrow_mut().back_drive_usteps_per_ms = usteps_per_ms;
    let crossed = rig
        .run_until(2000, |r| {
            let a = r.ctrl.angle_counts().expect("encoder ok");
            (i32::from(a) - i32::from(from_counts)).abs() > tol
        })
        .expect("drifts out of tolerance");
    let _ = crossed;
    let took = rig
        .run_until(200, |r| r.ctrl.joint_state() == JointState::Faulted)
        .expect("faults");
    assert_eq!(rig.ctrl.fault(), FaultCode::HoldError);
    took
}

#[test]
fn an_overload_back_driving_an_idle_active_joint_faults_hold_error() {
    let mut rig = active_rig();
    // ~0.4 counts per ms, about 2 deg/s: a slow sag.
    let took = sag_until_hold_error(&mut rig, -1, 0);
    let hold_ms = u64::from(rig.cfg.limits.hold_time_ms);
    // Faults hold_time_ms after the first poll beyond the tolerance (the
    // crossing poll counts as ms 0), within a poll.
    assert!(
        (hold_ms..=hold_ms + 2).contains(&took),
        "faulted {took} ms after leaving the tolerance"
    );
    rig.plant.borrow_mut().back_drive_usteps_per_ms = 0;
    assert_brake_locked_stepper_off(&mut rig);
}

#[test]
fn an_overload_after_a_move_or_while_prepared_faults_hold_error() {
    let mut rig = active_rig();
    assert_eq!(prepare(&mut rig, 1000, 1000, 1), CommandResult::Accepted);
    rig.general(GeneralCall::Start { move_id: 1 });
    rig.run_until(2000, |r| r.ctrl.joint_state() == JointState::Active)
        .expect("move ends");
    // A fast sag (the arm-level overload): faults quickly.
    let took = sag_until_hold_error(&mut rig, -20, 1000);
    assert!(took <= u64::from(rig.cfg.limits.hold_time_ms) + 2);

    let mut rig = active_rig();
    assert_eq!(prepare(&mut rig, 1000, 1000, 2), CommandResult::Accepted);
    sag_until_hold_error(&mut rig, 5, 0);
    assert_no_more_steps(&mut rig, 10);
}

#[test]
fn drift_within_the_hold_tolerance_or_shorter_than_the_hold_time_is_fine() {
    let mut rig = active_rig();
    // 30 counts off and staying there: within 45.
    rig.plant.borrow_mut().usteps = rig.cfg.motor.counts_to_usteps(30);
    rig.run_ms(500);
    assert_eq!(rig.ctrl.fault(), FaultCode::None);
    // 100 counts off for 10 ms (half the hold time), then back.
    rig.plant.borrow_mut().usteps = rig.cfg.motor.counts_to_usteps(100);
    rig.run_ms(10);
    rig.plant.borrow_mut().usteps = 0;
    rig.run_ms(500);
    assert_eq!(rig.ctrl.fault(), FaultCode::None);
    assert_eq!(rig.ctrl.joint_state(), JointState::Active);
}

#[test]
fn a_locked_or_passive_joint_is_not_hold_supervised() {
    let mut rig = passive_rig();
    // Hand-guided: moves freely.
    rig.plant.borrow_mut().back_drive_usteps_per_ms = 10;
    rig.run_ms(1000);
    assert_eq!(rig.ctrl.fault(), FaultCode::None);
    assert_eq!(rig.ctrl.joint_state(), JointState::Passive);
}

// ---- issue 18 #12: wrong direction ------------------------------------

#[test]
fn a_reversed_motor_faults_wrong_direction_before_the_following_error() {
    let mut cfg = JointConfig::DEFAULT;
    cfg.motor.direction = navi_joint::config::Direction::Inverted;
    let mut rig = Rig::new(cfg);
    rig.run_until(2000, |r| r.ctrl.joint_state() == JointState::Locked)
        .unwrap();
    set_mode(&mut rig, JointMode::Active);
    rig.run_until(3000, |r| r.ctrl.joint_state() == JointState::Active)
        .unwrap();
    assert_eq!(prepare(&mut rig, 2000, 2000, 1), CommandResult::Accepted);
    rig.general(GeneralCall::Start { move_id: 1 });
    rig.run_until(2000, |r| r.ctrl.joint_state() == JointState::Faulted)
        .expect("faults");
    assert_eq!(rig.ctrl.fault(), FaultCode::WrongDirection);
    // Early: the wrong-way travel is still well inside the following error.
    let wrong_way = -i32::from(rig.plant.borrow().angle_counts(&rig.cfg));
    assert!(wrong_way > 0, "went the wrong way");
    assert!(
        wrong_way < i32::from(rig.cfg.limits.following_error_counts) / 2,
        "faulted after {wrong_way} counts the wrong way"
    );
    assert_no_more_steps(&mut rig, 10);
}

// ---- issue 9 #3: a re-sent SET_MODE -----------------------------------

#[test]
fn a_resent_set_mode_is_a_duplicate_and_changes_nothing() {
    let mut rig = locked_rig();
    assert_eq!(
        set_mode(&mut rig, JointMode::Active),
        CommandResult::Accepted
    );
    rig.run_ms(50);
    let before = rig.ctrl.state();
    let brake = rig.ctrl.brake_state(BrakeUnit::Clutch);
    // The master lost the reply and sends it again mid-transition.
    assert_eq!(
        set_mode(&mut rig, JointMode::Active),
        CommandResult::Duplicate
    );
    assert_eq!(rig.ctrl.state(), before);
    assert_eq!(rig.ctrl.brake_state(BrakeUnit::Clutch), brake);
    // A different mode while the transition runs is still Busy.
    assert!(matches!(
        set_mode(&mut rig, JointMode::Passive),
        CommandResult::Rejected {
            reason: RejectReason::Busy,
            ..
        }
    ));
    rig.run_until(3000, |r| r.ctrl.joint_state() == JointState::Active)
        .expect("active");
    // Already in the mode: Duplicate, and a prepared move survives it.
    assert_eq!(
        set_mode(&mut rig, JointMode::Active),
        CommandResult::Duplicate
    );
    assert_eq!(prepare(&mut rig, 500, 1000, 1), CommandResult::Accepted);
    assert_eq!(
        set_mode(&mut rig, JointMode::Active),
        CommandResult::Duplicate
    );
    assert!(matches!(rig.ctrl.state(), State::Prepared(_)));
    // Locked twice.
    assert_eq!(
        set_mode(&mut rig, JointMode::Locked),
        CommandResult::Accepted
    );
    rig.run_until(3000, |r| r.ctrl.joint_state() == JointState::Locked)
        .expect("locked");
    assert_eq!(
        set_mode(&mut rig, JointMode::Locked),
        CommandResult::Duplicate
    );
    assert!(matches!(rig.ctrl.state(), State::Idle));
}

// ---- SAVE_CONFIG --------------------------------------------------------

#[test]
fn save_config_is_accepted_only_locked_with_the_stepper_off() {
    let refused = |r: CommandResult| {
        matches!(
            r,
            CommandResult::Rejected {
                reason: RejectReason::WrongMode,
                ..
            }
        )
    };
    // Power-up cycle still running.
    let mut rig = Rig::new(JointConfig::DEFAULT);
    rig.run_ms(5);
    assert!(refused(result(rig.command(JointCommand::SaveConfig))));
    assert!(!rig.ctrl.take_save_request());
    // Locked: accepted, one request for the board.
    rig.run_until(2000, |r| r.ctrl.joint_state() == JointState::Locked)
        .unwrap();
    assert!(!rig.ctrl.stepper_enabled());
    assert_eq!(
        result(rig.command(JointCommand::SaveConfig)),
        CommandResult::Accepted
    );
    assert!(rig.ctrl.take_save_request());
    assert!(!rig.ctrl.take_save_request(), "taken once");
    // Active (stepper on), transitions and passive: refused.
    set_mode(&mut rig, JointMode::Active);
    rig.run_ms(10);
    assert!(refused(result(rig.command(JointCommand::SaveConfig))));
    rig.run_until(3000, |r| r.ctrl.joint_state() == JointState::Active)
        .unwrap();
    assert!(refused(result(rig.command(JointCommand::SaveConfig))));
    set_mode(&mut rig, JointMode::Passive);
    rig.run_until(3000, |r| r.ctrl.joint_state() == JointState::Passive)
        .unwrap();
    assert!(refused(result(rig.command(JointCommand::SaveConfig))));
    assert!(!rig.ctrl.take_save_request());
    // Faulted with the stepper holding (brake failed): refused.
    let mut rig = active_rig();
    rig.plant.borrow_mut().units[BRAKE].sense_stuck_ma = Some(800);
    rig.run_ms(10);
    assert!(rig.ctrl.stepper_enabled());
    assert!(refused(result(rig.command(JointCommand::SaveConfig))));
    assert!(!rig.ctrl.take_save_request());
}
