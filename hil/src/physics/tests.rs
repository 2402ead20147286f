use super::*;
use embedded_hal::digital::OutputPin;
use embedded_hal::spi::SpiDevice;

const DT: u64 = DEFAULT_STEP_NS;

fn joint(params: JointParams) -> (JointPhysics, JointIo) {
    JointPhysics::new(params, 42, default_encoder_frame)
}

fn active_params() -> JointParams {
    JointParams {
        units_start: [BrakeStart::Locked, BrakeStart::Released],
        ..JointParams::DEFAULT
    }
}

/// `n` STEP pulses (one tick high, one low, like the firmware's step tick).
fn pulse(p: &mut JointPhysics, io: &mut JointIo, n: u32, positive: bool) {
    io.enable.set_low().unwrap();
    if positive {
        io.dir.set_high().unwrap();
    } else {
        io.dir.set_low().unwrap();
    }
    for _ in 0..n {
        io.step.set_high().unwrap();
        p.step(DT);
        io.step.set_low().unwrap();
        p.step(DT);
    }
}

fn run_ms(p: &mut JointPhysics, ms: u64) {
    for _ in 0..ms * 100 {
        p.step(DT);
    }
}

fn read_encoder(io: &mut JointIo) -> u16 {
    let mut buf = [0u8; 3];
    io.encoder.transfer_in_place(&mut buf).unwrap();
    u16::from_be_bytes([buf[0], buf[1]])
}

#[test]
fn active_joint_follows_the_steps_through_the_reducer() {
    let (mut p, mut io) = joint(active_params());
    assert!(p.snapshot().clutch_coupled && !p.snapshot().brake_holding);
    // 1600 microsteps = 1/100 joint revolution at 200*16*50.
    pulse(&mut p, &mut io, 1600, true);
    assert!(
        (p.angle_rad() - TAU / 100.0).abs() < 1e-9,
        "{}",
        p.angle_rad()
    );
    assert_eq!(p.snapshot().encoder_raw, 655); // 65536/100 rounded
    let read = read_encoder(&mut io);
    assert!((654..=656).contains(&read), "{read}");
    pulse(&mut p, &mut io, 3200, false);
    assert!((p.angle_rad() + TAU / 100.0).abs() < 1e-9);
    assert_eq!(
        p.snapshot().encoder_raw,
        (65_536 - 655) as u16,
        "wraps like the 16-bit encoder"
    );
    assert_eq!(p.snapshot().missed_usteps, 0);
}

#[test]
fn released_clutch_spins_the_stepper_without_moving_the_joint() {
    let params = JointParams {
        units_start: [BrakeStart::Released, BrakeStart::Released],
        ..JointParams::DEFAULT
    };
    let (mut p, mut io) = joint(params);
    pulse(&mut p, &mut io, 1000, true);
    assert_eq!(p.angle_rad(), 0.0);
    assert_eq!(p.snapshot().rotor_usteps, 1000);
}

#[test]
fn clutch_engages_at_the_current_rotor_position() {
    let params = JointParams {
        units_start: [BrakeStart::Released, BrakeStart::Released],
        ..JointParams::DEFAULT
    };
    let (mut p, mut io) = joint(params);
    pulse(&mut p, &mut io, 500, true); // rotor moves alone
                                       // Lock the clutch with its motor: forward until the shoes press.
    io.bridge[CLUTCH][0].set_high().unwrap();
    run_ms(&mut p, 1500);
    io.bridge[CLUTCH][0].set_low().unwrap();
    run_ms(&mut p, 10);
    assert!(p.snapshot().clutch_coupled);
    pulse(&mut p, &mut io, 1600, true);
    assert!(
        (p.angle_rad() - TAU / 100.0).abs() < 1e-9,
        "no jump on engagement"
    );
}

#[test]
fn locked_brake_holds_and_a_coupled_stepper_misses_its_steps() {
    let params = JointParams {
        units_start: [BrakeStart::Locked, BrakeStart::Locked],
        ..JointParams::DEFAULT
    };
    let (mut p, mut io) = joint(params);
    pulse(&mut p, &mut io, 800, true);
    assert_eq!(p.angle_rad(), 0.0);
    assert_eq!(p.snapshot().missed_usteps, 800);
}

#[test]
fn overload_beyond_stepper_torque_misses_steps_and_sags() {
    let (mut p, mut io) = joint(active_params());
    pulse(&mut p, &mut io, 400, true);
    let before = p.angle_rad();
    p.set_faults(JointFaults {
        // 17 N*m: above the stepper's 0.4 * 50 * 0.7 = 14 N*m at the joint,
        // below the clutch's 20 N*m (more would slip the clutch instead).
        overload_from_ns: Some((p.now_ns(), 17.0)),
        ..JointFaults::default()
    });
    pulse(&mut p, &mut io, 400, true);
    let s = p.snapshot();
    assert_eq!(s.missed_usteps, 400);
    assert!(p.angle_rad() < before, "the load drags the joint back");
}

#[test]
fn gravity_within_stepper_torque_costs_no_steps() {
    let params = JointParams {
        load: LoadParams {
            gravity_nm: 10.0,
            ..LoadParams::default()
        },
        ..active_params()
    };
    let (mut p, mut io) = joint(params);
    pulse(&mut p, &mut io, 2000, true);
    assert_eq!(p.snapshot().missed_usteps, 0);
}

#[test]
fn stalled_motor_never_moves_the_joint() {
    let (mut p, mut io) = joint(active_params());
    p.set_faults(JointFaults {
        stall_from_ns: Some(0),
        ..JointFaults::default()
    });
    pulse(&mut p, &mut io, 1000, true);
    assert_eq!(p.angle_rad(), 0.0);
    assert_eq!(p.snapshot().missed_usteps, 1000);
}

#[test]
fn passive_hand_moves_the_joint_and_the_encoder_follows() {
    let params = JointParams {
        units_start: [BrakeStart::Released, BrakeStart::Released],
        ..JointParams::DEFAULT
    };
    let (mut p, mut io) = joint(params);
    // The hand guides the joint to 0.3 rad after 100 ms.
    p.set_hand(Some(Box::new(|t_ns| {
        (t_ns > 100_000_000).then_some(HandAction::Angle(0.3))
    })));
    run_ms(&mut p, 100);
    assert_eq!(p.angle_rad(), 0.0);
    run_ms(&mut p, 400); // 1 rad/s hand speed: 0.3 rad in 300 ms
    assert!((p.angle_rad() - 0.3).abs() < 1e-9, "{}", p.angle_rad());
    let expect = (0.3 / TAU * 65_536.0).round() as i64;
    let read = i64::from(read_encoder(&mut io));
    assert!((read - expect).abs() <= 1, "{read} vs {expect}");
}

#[test]
fn locked_brake_stops_the_hand() {
    let (mut p, _io) = joint(JointParams::DEFAULT); // brake locked at start
    p.set_hand(Some(Box::new(|_| Some(HandAction::Angle(0.5)))));
    run_ms(&mut p, 200);
    assert_eq!(p.angle_rad(), 0.0);
}

#[test]
fn brake_locks_from_its_pins_and_current_crosses_threshold() {
    let params = JointParams {
        units_start: [BrakeStart::Released, BrakeStart::Released],
        ..JointParams::DEFAULT
    };
    let (mut p, mut io) = joint(params);
    assert!(!p.snapshot().brake_holding);
    // What the firmware does: drive forward, ignore 30 ms of inrush, stop
    // when the current exceeds 600 mA.
    io.bridge[BRAKE][0].set_high().unwrap();
    let mut t_ms = 0;
    loop {
        run_ms(&mut p, 1);
        t_ms += 1;
        let ma = io.current.read_unit_ma(BRAKE);
        if t_ms > 30 && ma > 600 {
            break;
        }
        assert!(t_ms < 1500, "no threshold within the lock timeout");
    }
    io.bridge[BRAKE][0].set_low().unwrap();
    run_ms(&mut p, 5);
    assert!(p.snapshot().brake_holding);
    assert_eq!(io.current.read_unit_ma(BRAKE), 0);
    assert_eq!(io.current.read_unit_ma(CLUTCH), 0);
}

#[test]
fn encoder_error_fault_sets_the_flag_from_its_time() {
    let (mut p, mut io) = joint(JointParams::DEFAULT);
    p.set_faults(JointFaults {
        encoder_error_from_ns: Some(1_000_000),
        ..JointFaults::default()
    });
    let mut buf = [0u8; 3];
    io.encoder.transfer_in_place(&mut buf).unwrap();
    assert_eq!(buf[2] & 0x80, 0);
    run_ms(&mut p, 2);
    io.encoder.transfer_in_place(&mut buf).unwrap();
    assert_ne!(buf[2] & 0x80, 0);
}

#[test]
fn same_seed_same_run() {
    let run = |seed| {
        let (mut p, mut io) = JointPhysics::new(active_params(), seed, default_encoder_frame);
        let mut reads = Vec::new();
        for _ in 0..50 {
            pulse(&mut p, &mut io, 10, true);
            reads.push(read_encoder(&mut io));
        }
        (reads, p.snapshot())
    };
    assert_eq!(run(1), run(1));
    assert_ne!(run(1).0, run(2).0, "noise differs between seeds");
}

#[test]
fn locked_brake_holds_a_push_up_to_its_holding_torque_then_slips() {
    let params = JointParams {
        load: LoadParams::default(),
        ..JointParams::DEFAULT
    };
    let (mut p, _io) = joint(params);
    assert!(p.snapshot().brake_holding);
    // 15 N*m: held (thesis: about 19-20 N*m).
    p.set_hand(Some(Box::new(|_| Some(HandAction::Torque(15.0)))));
    run_ms(&mut p, 100);
    assert_eq!(p.angle_rad(), 0.0);
    // 25 N*m: the drum slips and the joint turns.
    p.set_hand(Some(Box::new(|_| Some(HandAction::Torque(25.0)))));
    run_ms(&mut p, 100);
    assert!(p.angle_rad() > 0.1, "{}", p.angle_rad());
}

#[test]
fn pushing_a_free_joint_turns_it_against_the_damping() {
    let params = JointParams {
        units_start: [BrakeStart::Released, BrakeStart::Released],
        ..JointParams::DEFAULT
    };
    let (mut p, _io) = joint(params);
    p.set_hand(Some(Box::new(|_| Some(HandAction::Torque(-5.0)))));
    run_ms(&mut p, 200);
    // -5 N*m / 10 N*m*s/rad = -0.5 rad/s for 0.2 s.
    assert!((p.angle_rad() + 0.1).abs() < 1e-6, "{}", p.angle_rad());
}

#[test]
fn pushing_an_active_joint_harder_than_the_stepper_loses_steps() {
    let (mut p, mut io) = joint(active_params());
    p.set_hand(Some(Box::new(|_| Some(HandAction::Torque(-16.0)))));
    pulse(&mut p, &mut io, 200, true);
    assert_eq!(p.snapshot().missed_usteps, 200);
    assert!(p.angle_rad() < 0.0, "the push back-drives the joint");
}

#[test]
fn reversed_motor_turns_the_joint_against_dir() {
    let (mut p, mut io) = joint(active_params());
    pulse(&mut p, &mut io, 1600, true);
    assert!(p.angle_rad() > 0.0);
    let before = p.angle_rad();
    p.set_faults(JointFaults {
        reversed_motor: true,
        ..JointFaults::default()
    });
    // DIR high ("positive") now turns the joint negative, the same amount.
    pulse(&mut p, &mut io, 1600, true);
    assert!(
        p.angle_rad().abs() < 1e-9,
        "{} from {before}",
        p.angle_rad()
    );
    assert_eq!(
        p.snapshot().driver_usteps,
        0,
        "the driver's count follows the motor"
    );
    p.set_faults(JointFaults::default());
    pulse(&mut p, &mut io, 1600, true);
    assert!((p.angle_rad() - before).abs() < 1e-9, "{}", p.angle_rad());
}
