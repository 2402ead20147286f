//! Deterministic physics of one joint (fixed step, seeded): stepper driver
//! and reducer, load torque and missed steps, clutch and brake units with
//! their DC motors, a scripted hand in passive mode, the 16-bit encoder.
//!
//! Per step the physics reads the firmware's outputs through
//! [`JointSignals`] (STEP edges already counted by the driver model, DIR,
//! ENABLE, H-bridge inputs) and writes what the firmware senses back (motor
//! currents, the encoder's true reading).
//!
//! Coupling rules (hardware.md, Fig. 14): the brake holds the joint to the
//! frame when its holding torque covers the load; the clutch couples the
//! stepper to the joint when its holding torque covers the load; with both
//! released a scripted hand may move the joint (without a hand the joint
//! stays where it is: a person is holding the arm).

pub mod brake;
pub mod io;

use std::f64::consts::TAU;
use std::sync::Arc;

pub use brake::{BrakeMotor, BrakeParams, BrakeStart, Drive};
pub use io::{
    default_encoder_frame, DriverPolarity, EmuCurrentSense, EmuEncoder, EmuPin, EncoderFrameFn,
    EncoderNoise, JointSignals, PinRole, BRAKE, CLUTCH,
};

use crate::rng::Rng64;

/// Default physics step: 10 us (the joint firmware's step-tick period, so
/// every STEP pulse falls in its own step).
pub const DEFAULT_STEP_NS: u64 = 10_000;

/// Encoder counts per joint revolution (16-bit absolute encoder): the
/// protocol's angle unit, the same one the joint firmware uses.
pub const ENCODER_COUNTS_PER_REV: u32 = navi_protocol::ENCODER_COUNTS_PER_REV;

/// Stepper, driver and reducer (hardware.md assumed defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveParams {
    /// Full steps per motor revolution.
    pub full_steps_per_rev: u32,
    /// Driver microsteps per full step.
    pub microsteps: u32,
    /// Reducer ratio (motor revolutions per joint revolution).
    pub reducer_ratio: f64,
    /// Motor holding torque at standstill (NEMA 17 class).
    pub holding_torque_nm: f64,
    /// Reducer efficiency (motor torque to joint torque).
    pub reducer_efficiency: f64,
    /// Motor speed at which the pull-out torque falls to zero (linear model).
    pub zero_torque_speed_rad_s: f64,
    /// Torque left with the driver disabled (detent), fraction of holding.
    pub detent_fraction: f64,
    /// How fast an overloaded, stationary rotor is dragged by the load.
    pub slip_speed_joint_rad_s: f64,
}

impl DriveParams {
    /// 200 steps x 16 microsteps x 50:1, 0.4 N*m stepper.
    pub const DEFAULT: Self = Self {
        full_steps_per_rev: 200,
        microsteps: 16,
        reducer_ratio: 50.0,
        holding_torque_nm: 0.4,
        reducer_efficiency: 0.7,
        zero_torque_speed_rad_s: 600.0,
        detent_fraction: 0.05,
        slip_speed_joint_rad_s: 0.2,
    };

    /// Microsteps per joint revolution (160 000 by default).
    pub fn usteps_per_joint_rev(&self) -> f64 {
        f64::from(self.full_steps_per_rev) * f64::from(self.microsteps) * self.reducer_ratio
    }

    /// Joint radians per microstep.
    pub fn rad_per_ustep(&self) -> f64 {
        TAU / self.usteps_per_joint_rev()
    }

    /// Torque the stepper can apply at the joint at `motor_speed_rad_s`.
    pub fn available_joint_nm(&self, enabled: bool, motor_speed_rad_s: f64) -> f64 {
        let motor_nm = if enabled {
            let f = (1.0 - motor_speed_rad_s.abs() / self.zero_torque_speed_rad_s).max(0.0);
            self.holding_torque_nm * f
        } else {
            self.holding_torque_nm * self.detent_fraction
        };
        motor_nm * self.reducer_ratio * self.reducer_efficiency
    }
}

impl Default for DriveParams {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// Load on the joint: `gravity_nm * cos(q + gravity_phase_rad) + constant_nm`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct LoadParams {
    /// Peak gravity torque of the links beyond this joint.
    pub gravity_nm: f64,
    /// Joint angle (negated) at which gravity torque peaks.
    pub gravity_phase_rad: f64,
    /// Constant external torque.
    pub constant_nm: f64,
}

impl LoadParams {
    fn torque_nm(&self, q_rad: f64) -> f64 {
        if self.gravity_nm == 0.0 {
            return self.constant_nm;
        }
        self.gravity_nm * (q_rad + self.gravity_phase_rad).cos() + self.constant_nm
    }
}

/// Everything one joint's physics is made of.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointParams {
    /// Stepper, driver, reducer.
    pub drive: DriveParams,
    /// Load torque.
    pub load: LoadParams,
    /// Clutch (index CLUTCH) and brake (index BRAKE) units.
    pub units: [BrakeParams; 2],
    /// Where each unit's slider starts.
    pub units_start: [BrakeStart; 2],
    /// Joint angle at start.
    pub initial_angle_rad: f64,
    /// Raw encoder reading at joint angle 0.
    pub encoder_zero_raw: u16,
    /// Encoder noise and glitches.
    pub encoder_noise: EncoderNoise,
    /// Driver input polarity.
    pub polarity: DriverPolarity,
    /// Torque a person guiding the arm applies: a brake or clutch holding at
    /// least this much stops the hand.
    pub hand_force_nm: f64,
    /// Fastest a hand moves the joint.
    pub hand_speed_rad_s: f64,
    /// A free joint pushed by a [`HandAction::Torque`] turns at torque /
    /// this (the arm's friction and the person's own damping).
    pub hand_damping_nm_s_per_rad: f64,
}

impl JointParams {
    /// The assumed joint: 50:1 stepper drive, brake locked and clutch
    /// released at start, gravity 2 N*m, encoder noise +-1 count.
    pub const DEFAULT: Self = Self {
        drive: DriveParams::DEFAULT,
        load: LoadParams {
            gravity_nm: 2.0,
            gravity_phase_rad: 0.0,
            constant_nm: 0.0,
        },
        units: [BrakeParams::DEFAULT, BrakeParams::DEFAULT],
        units_start: [BrakeStart::Released, BrakeStart::Locked],
        initial_angle_rad: 0.0,
        encoder_zero_raw: 0,
        encoder_noise: EncoderNoise {
            noise_counts: 1,
            glitch_rate: 0.0,
        },
        polarity: DriverPolarity {
            dir_high_positive: true,
            enable_active_high: false,
        },
        hand_force_nm: 5.0,
        hand_speed_rad_s: 1.0,
        hand_damping_nm_s_per_rad: 10.0,
    };
}

impl Default for JointParams {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// Faults injected into one joint's physics (times in emulated ns).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct JointFaults {
    /// From this time the joint is mechanically jammed: no step moves it.
    pub stall_from_ns: Option<u64>,
    /// From `.0` an extra load torque `.1` (N*m) acts (overload: missed steps).
    pub overload_from_ns: Option<(u64, f64)>,
    /// Per unit: the current plateaus at this value (never reaches threshold).
    pub unit_plateau_ma: [Option<u16>; 2],
    /// From this time the encoder reports its ERR flag.
    pub encoder_error_from_ns: Option<u64>,
    /// The motor is wired reversed (one coil pair swapped): DIR high turns
    /// it the way the firmware calls negative, so the encoder moves against
    /// the commanded direction. Applies from [`JointPhysics::set_faults`]
    /// on (the emulator otherwise forces the polarity the firmware drives).
    pub reversed_motor: bool,
}

/// What a scripted hand does at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum HandAction {
    /// Guides the joint towards this angle (rad), at most
    /// `hand_speed_rad_s`, pushing with at most `hand_force_nm`: a locked
    /// brake or clutch stops it.
    Angle(f64),
    /// Pushes with this torque (N*m, positive = towards positive angles).
    /// It adds to the load, so it can overcome a brake's holding torque or
    /// back-drive the stepper (missed steps), and turns a free joint.
    Torque(f64),
}

/// A scripted hand: given emulated time (ns), what it does (None = not
/// touching).
pub type Hand = Box<dyn FnMut(u64) -> Option<HandAction> + Send>;

/// What the physics exposes to tests and telemetry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointSnapshot {
    /// Emulated time, ns.
    pub now_ns: u64,
    /// True joint angle.
    pub angle_rad: f64,
    /// True (noise-free) encoder raw reading.
    pub encoder_raw: u16,
    /// Rotor position in microsteps (mechanical, after missed steps).
    pub rotor_usteps: i64,
    /// Microsteps the driver commanded.
    pub driver_usteps: i64,
    /// Microsteps commanded that the rotor did not follow.
    pub missed_usteps: u64,
    /// Whether the clutch couples stepper and joint now.
    pub clutch_coupled: bool,
    /// Whether the brake holds the joint now.
    pub brake_holding: bool,
    /// Per unit: motor current in mA.
    pub current_ma: [f64; 2],
    /// Per unit: slider position in mm (0 = shoes touch the drum).
    pub slider_mm: [f64; 2],
}

/// One joint's physics.
pub struct JointPhysics {
    params: JointParams,
    signals: Arc<JointSignals>,
    faults: JointFaults,
    hand: Option<Hand>,
    now_ns: u64,
    angle_rad: f64,
    rotor_usteps: i64,
    /// Sub-microstep slip accumulated while the load drags the rotor.
    slip_usteps: f64,
    seen_driver_usteps: i64,
    missed_usteps: u64,
    /// Joint angle minus rotor angle while coupled (set when the clutch couples).
    clutch_offset_rad: f64,
    clutch_coupled: bool,
    brake_holding: bool,
    /// Low-passed motor speed estimate (from the step rate).
    motor_speed_rad_s: f64,
    units: [BrakeMotor; 2],
    rad_per_ustep: f64,
    motor_rad_per_ustep: f64,
}

/// The firmware-facing handles of one emulated joint.
#[derive(Debug, Clone)]
pub struct JointIo {
    /// Shared signals (for custom pins or inspection).
    pub signals: Arc<JointSignals>,
    /// Stepper driver STEP.
    pub step: EmuPin,
    /// Stepper driver DIR.
    pub dir: EmuPin,
    /// Stepper driver ENABLE.
    pub enable: EmuPin,
    /// H-bridge [unit][IN1, IN2] pins.
    pub bridge: [[EmuPin; 2]; 2],
    /// Encoder SPI device.
    pub encoder: EmuEncoder,
    /// Brake motor current sense.
    pub current: EmuCurrentSense,
}

impl JointPhysics {
    /// A joint with `params`, its encoder noise seeded from `seed`, its
    /// encoder frame built by `frame_fn`; returns the physics and the
    /// firmware-facing I/O.
    pub fn new(params: JointParams, seed: u64, frame_fn: EncoderFrameFn) -> (Self, JointIo) {
        let signals = JointSignals::new(params.polarity);
        let pin = |role| EmuPin::new(signals.clone(), role);
        let bridge_pin = |unit, leg| pin(PinRole::Bridge { unit, leg });
        let io = JointIo {
            step: pin(PinRole::Step),
            dir: pin(PinRole::Dir),
            enable: pin(PinRole::Enable),
            bridge: [
                [bridge_pin(CLUTCH, 0), bridge_pin(CLUTCH, 1)],
                [bridge_pin(BRAKE, 0), bridge_pin(BRAKE, 1)],
            ],
            encoder: EmuEncoder::new(
                signals.clone(),
                frame_fn,
                params.encoder_noise,
                Rng64::new(seed).fork(1).next_u64(),
            ),
            current: EmuCurrentSense::new(signals.clone()),
            signals: signals.clone(),
        };
        let mut units = [
            BrakeMotor::new(params.units[CLUTCH], params.units_start[CLUTCH]),
            BrakeMotor::new(params.units[BRAKE], params.units_start[BRAKE]),
        ];
        for u in &mut units {
            u.set_plateau_ma(None);
        }
        let mut phys = Self {
            params,
            signals,
            faults: JointFaults::default(),
            hand: None,
            now_ns: 0,
            angle_rad: params.initial_angle_rad,
            rotor_usteps: 0,
            slip_usteps: 0.0,
            seen_driver_usteps: 0,
            missed_usteps: 0,
            clutch_offset_rad: params.initial_angle_rad,
            clutch_coupled: false,
            brake_holding: false,
            motor_speed_rad_s: 0.0,
            units,
            rad_per_ustep: params.drive.rad_per_ustep(),
            motor_rad_per_ustep: TAU
                / (f64::from(params.drive.full_steps_per_rev) * f64::from(params.drive.microsteps)),
        };
        phys.update_coupling(phys.load_nm());
        phys.publish_encoder();
        (phys, io)
    }

    /// Installs faults (replacing earlier ones).
    pub fn set_faults(&mut self, faults: JointFaults) {
        self.faults = faults;
        self.signals.set_dir_reversed(faults.reversed_motor);
        for (u, plateau) in self.units.iter_mut().zip(faults.unit_plateau_ma) {
            u.set_plateau_ma(plateau);
        }
    }

    /// Installed faults.
    pub fn faults(&self) -> JointFaults {
        self.faults
    }

    /// Attaches (or removes) the scripted hand.
    pub fn set_hand(&mut self, hand: Option<Hand>) {
        self.hand = hand;
    }

    /// Emulated time, ns.
    pub fn now_ns(&self) -> u64 {
        self.now_ns
    }

    /// True joint angle.
    pub fn angle_rad(&self) -> f64 {
        self.angle_rad
    }

    /// The brake/clutch unit `unit` (CLUTCH or BRAKE).
    pub fn unit(&self, unit: usize) -> Option<&BrakeMotor> {
        self.units.get(unit)
    }

    /// State for tests and telemetry.
    pub fn snapshot(&self) -> JointSnapshot {
        JointSnapshot {
            now_ns: self.now_ns,
            angle_rad: self.angle_rad,
            encoder_raw: self.signals.encoder().0,
            rotor_usteps: self.rotor_usteps,
            driver_usteps: self.signals.driver_usteps(),
            missed_usteps: self.missed_usteps,
            clutch_coupled: self.clutch_coupled,
            brake_holding: self.brake_holding,
            current_ma: [self.units[0].current_ma(), self.units[1].current_ma()],
            slider_mm: [self.units[0].slider_mm(), self.units[1].slider_mm()],
        }
    }

    fn active(from: Option<u64>, now: u64) -> bool {
        from.is_some_and(|t| now >= t)
    }

    fn load_nm(&self) -> f64 {
        let extra = match self.faults.overload_from_ns {
            Some((t, nm)) if self.now_ns >= t => nm,
            _ => 0.0,
        };
        self.params.load.torque_nm(self.angle_rad) + extra
    }

    fn update_coupling(&mut self, load_nm: f64) {
        let load = load_nm.abs();
        self.brake_holding = self.units[BRAKE].holding_nm() >= load.max(1e-9);
        let coupled = self.units[CLUTCH].holding_nm() >= load.max(1e-9);
        if coupled && !self.clutch_coupled {
            // The clutch engages wherever stepper and joint happen to be.
            self.clutch_offset_rad = self.angle_rad - self.rotor_usteps as f64 * self.rad_per_ustep;
        }
        self.clutch_coupled = coupled;
    }

    fn publish_encoder(&self) {
        let counts = (self.angle_rad / TAU * f64::from(ENCODER_COUNTS_PER_REV)).round() as i64;
        let raw = (counts + i64::from(self.params.encoder_zero_raw))
            .rem_euclid(i64::from(ENCODER_COUNTS_PER_REV)) as u16;
        let err = Self::active(self.faults.encoder_error_from_ns, self.now_ns);
        self.signals.set_encoder(raw, err);
    }

    /// Advances the joint by `dt_ns` (use a fixed step, e.g. [`DEFAULT_STEP_NS`]).
    pub fn step(&mut self, dt_ns: u64) {
        let dt_s = dt_ns as f64 * 1e-9;
        self.now_ns += dt_ns;

        // Brake and clutch motors (skipped at rest with the bridge off).
        for (i, unit) in self.units.iter_mut().enumerate() {
            let (in1, in2) = self.signals.bridge(i);
            let drive = Drive::from_pins(in1, in2);
            if unit.is_idle(drive) {
                if unit.current_ma() != 0.0 {
                    unit.step(drive, dt_s);
                    self.signals.set_current_ma(i, 0);
                }
                continue;
            }
            unit.step(drive, dt_s);
            self.signals
                .set_current_ma(i, unit.current_ma().round() as u32);
        }
        let now = self.now_ns;
        let hand = self.hand.as_mut().and_then(|h| h(now));
        // Load convention: a positive load drags the joint negative.
        let hand_nm = match hand {
            Some(HandAction::Torque(nm)) if nm.is_finite() => nm,
            _ => 0.0,
        };
        let load = self.load_nm() - hand_nm;
        self.update_coupling(load);

        // Microsteps the driver commanded since the last step.
        let driver = self.signals.driver_usteps();
        let delta = driver - self.seen_driver_usteps;
        self.seen_driver_usteps = driver;
        let inst_speed = delta as f64 * self.motor_rad_per_ustep / dt_s.max(1e-12);
        // ~1 ms low-pass: the pull-out torque depends on the sustained rate.
        let alpha = (dt_s / 1e-3).min(1.0);
        self.motor_speed_rad_s += alpha * (inst_speed - self.motor_speed_rad_s);

        let jammed = Self::active(self.faults.stall_from_ns, self.now_ns);
        let enabled = self.signals.driver_enabled();
        let available = self
            .params
            .drive
            .available_joint_nm(enabled, self.motor_speed_rad_s);

        if self.brake_holding {
            // Joint fixed to the frame; a coupled rotor cannot turn either.
            if self.clutch_coupled {
                self.missed_usteps += delta.unsigned_abs();
            } else {
                self.rotor_usteps += delta;
            }
        } else if self.clutch_coupled {
            if jammed || load.abs() > available {
                self.missed_usteps += delta.unsigned_abs();
                if !jammed && load.abs() > available {
                    // The load back-drives the rotor (lost steps, joint sags).
                    self.slip_usteps -=
                        load.signum() * self.params.drive.slip_speed_joint_rad_s * dt_s
                            / self.rad_per_ustep;
                    let whole = self.slip_usteps.trunc();
                    self.rotor_usteps += whole as i64;
                    self.slip_usteps -= whole;
                }
            } else {
                self.rotor_usteps += delta;
            }
            self.angle_rad = self.clutch_offset_rad + self.rotor_usteps as f64 * self.rad_per_ustep;
        } else {
            // Stepper spins freely; the joint follows the hand if it can.
            self.rotor_usteps += delta;
            match hand {
                Some(HandAction::Angle(target)) if target.is_finite() => {
                    let blocked = self.units[BRAKE].holding_nm() >= self.params.hand_force_nm
                        || self.units[CLUTCH].holding_nm() >= self.params.hand_force_nm;
                    if !blocked {
                        let max_step = self.params.hand_speed_rad_s * dt_s;
                        self.angle_rad += (target - self.angle_rad).clamp(-max_step, max_step);
                    }
                }
                Some(HandAction::Torque(_)) => {
                    // Brake or clutch slipping, or both released: the push
                    // turns the joint against the damping.
                    let d = self.params.hand_damping_nm_s_per_rad.max(1e-6);
                    self.angle_rad += hand_nm / d * dt_s;
                }
                _ => {}
            }
        }
        self.publish_encoder();
    }
}

#[cfg(test)]
mod tests;
