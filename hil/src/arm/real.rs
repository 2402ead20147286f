//! The real firmware cores on the emulated hardware: `navi_joint`'s
//! `JointController` on the emulated pins, encoder and current sense, and
//! `navi_master`'s `Master` on the emulated bus; [`EmulatedArm`] is the arm
//! built from them.

use std::collections::VecDeque;
use std::convert::Infallible;

use embedded_hal::i2c::I2c;
use navi_joint::brake::{unit_index, BrakeUnit, CurrentSense, PinHBridge};
use navi_joint::{JointConfig, JointController, JointHardware, Ticks};
use navi_master::config::MasterConfig;
use navi_master::{Master, MasterSaveError};
use navi_protocol::link::{ConfigSource, MAX_LINK_FRAME};
use navi_protocol::timing::BusTiming;

use super::engine::{ArmConfig, ArmEngine, ArmError, JointCore, MasterCore};
use crate::i2c::{I2cTarget, ProtocolTiming};
use crate::physics::{DriverPolarity, EmuCurrentSense, EmuEncoder, EmuPin, JointIo, JointParams};
use crate::pty::LinkEndpoint;

/// Firmware build id the emulated master reports (0xE = emulator).
pub const EMULATOR_BUILD_ID: u32 = 0xE000_0001;

/// Stepper-driver polarity the joint firmware drives: ENABLE high = on,
/// DIR high = positive with `Direction::Normal`.
pub const JOINT_POLARITY: DriverPolarity = DriverPolarity {
    dir_high_positive: true,
    enable_active_high: true,
};

/// The joint firmware's encoder frame (one definition: `navi_joint::encoder`).
pub fn joint_encoder_frame(raw: u16, sensor_error: bool, out: &mut [u8]) {
    let f = navi_joint::encoder::encode_frame(raw, sensor_error);
    for (slot, b) in out.iter_mut().zip(f) {
        *slot = b;
    }
}

/// The emulated current sense behind the joint firmware's trait.
pub struct Sense(pub EmuCurrentSense);

impl CurrentSense for Sense {
    type Error = Infallible;
    fn read_ma(&mut self, unit: BrakeUnit) -> Result<u16, Infallible> {
        Ok(self.0.read_unit_ma(unit_index(unit)))
    }
}

/// One H-bridge from two emulated pins.
pub type Bridge = PinHBridge<EmuPin, EmuPin>;

/// The joint controller type on emulated hardware.
pub type EmuJointController = JointController<EmuEncoder, EmuPin, EmuPin, EmuPin, Bridge, Sense>;

/// The emulated joint's configuration flash: the board's geometry (three
/// 16 KiB sectors, STM32F411 sectors 1-3) on the store's RAM flash model.
pub type JointFlash = navi_store::ram::RamFlash<{ 48 * 1024 }, { 16 * 1024 }>;

/// A real joint core as an arm [`JointCore`], with its configuration store
/// (the same `navi-store` code the board runs, over [`JointFlash`]).
pub struct RealJoint(pub EmuJointController, pub Box<JointFlash>);

fn ticks(now_ns: u64) -> Ticks {
    Ticks::from_us(now_ns / 1000)
}

impl RealJoint {
    /// Joint `index` with the default firmware configuration on `io`.
    pub fn new(index: usize, io: JointIo) -> Self {
        let [[c1, c2], [b1, b2]] = io.bridge;
        let hw = JointHardware {
            encoder: io.encoder,
            step: io.step,
            dir: io.dir,
            enable: io.enable,
            clutch: PinHBridge::new(c1, c2),
            brake: PinHBridge::new(b1, b2),
            current: Sense(io.current),
        };
        // As the board boots: the stored configuration, or the defaults for
        // this index when the store is blank (a new board).
        let mut flash = Box::new(JointFlash::new());
        let (cfg, outcome) = navi_store::load_joint(&mut *flash, index as u8).unwrap_or((
            JointConfig::for_joint(index as u8),
            navi_store::LoadOutcome::Loaded,
        ));
        let mut core = JointController::new(cfg, hw, Ticks::ZERO);
        if outcome.is_fault() {
            core.report_config_invalid(Ticks::ZERO);
        }
        Self(core, flash)
    }

    /// What the joint's store holds (`None`: nothing saved yet, or no
    /// usable copy): what it would boot with after a power cycle.
    pub fn stored_config(&mut self) -> Option<JointConfig> {
        let index = self.0.config().joint_index;
        match navi_store::load_joint(&mut *self.1, index) {
            Ok((cfg, navi_store::LoadOutcome::Loaded)) => Some(cfg),
            _ => None,
        }
    }
}

impl I2cTarget for RealJoint {
    fn address(&self) -> u8 {
        self.0.i2c_address()
    }
    fn address_matched(&mut self, general_call: bool, read: bool) {
        self.0.i2c_address_matched(general_call, read)
    }
    fn byte_written(&mut self, byte: u8) -> bool {
        self.0.i2c_byte_written(byte)
    }
    fn byte_requested(&mut self) -> u8 {
        self.0.i2c_byte_requested()
    }
    fn stop(&mut self, now_ns: u64) {
        self.0.i2c_stop(ticks(now_ns))
    }
}

impl JointCore for RealJoint {
    fn step_tick(&mut self) {
        let _ = self.0.step_tick();
    }
    fn poll(&mut self, now_ns: u64) {
        self.0.poll(ticks(now_ns));
        // SAVE_CONFIG (accepted only while locked, stepper off): the board
        // writes its store from the main loop after poll; so does this.
        // The emulated flash erases instantly (the board's stall of up to
        // 0.5 s is not modelled).
        if self.0.take_save_request() {
            let cfg = *self.0.config();
            let _ = navi_store::save_joint(&mut *self.1, &cfg);
        }
    }
}

/// The real master core as the arm's [`MasterCore`] and link endpoint.
pub struct RealMaster {
    /// The core.
    pub master: Master,
    /// Encoded frames not yet taken by the pty.
    pending: VecDeque<u8>,
    /// From this emulated time (ns) the board's E-stop button is pressed.
    estop_button_at_ns: Option<u64>,
    /// The master board's configuration store (the same `navi-store` record
    /// ring as the board, over a RAM model of sectors 1-3), blank at start.
    flash: Box<JointFlash>,
}

/// The master board's E-stop input as its GPIO read would give it, every
/// master poll (the core debounces and reacts to the level).
fn drive_estop_input(master: &mut Master, pressed: bool, now_us: u64) {
    master.set_estop_input(pressed, now_us);
}

impl RealMaster {
    /// A master for `joints` joints (addresses from the default arm).
    pub fn new(joints: usize) -> Result<Self, ArmError> {
        let mut cfg = MasterConfig::default_arm(EMULATOR_BUILD_ID);
        cfg.joint_addrs.truncate(joints);
        Self::with_config(cfg)
    }

    /// A master with `cfg` (cycle rate, bus clock, watchdog, addresses).
    pub fn with_config(cfg: MasterConfig) -> Result<Self, ArmError> {
        let mut master = Master::new(cfg).map_err(|e| ArmError::Core(format!("{e:?}")))?;
        // A new board: nothing stored yet, so the master runs on `cfg` (its
        // defaults) and accepts SaveMasterConfig like the board does.
        master.set_config_source(ConfigSource::DefaultsBlank);
        Ok(Self {
            master,
            pending: VecDeque::new(),
            estop_button_at_ns: None,
            flash: Box::new(JointFlash::new()),
        })
    }

    /// What the master's store holds (`None`: nothing saved yet, or no
    /// usable copy): what the master would start with after a power cycle.
    pub fn stored_config(&mut self) -> Option<MasterConfig> {
        let defaults = self.master.config().clone();
        match navi_store::load_master(&mut *self.flash, defaults) {
            Ok((cfg, navi_store::LoadOutcome::Loaded)) => Some(cfg),
            _ => None,
        }
    }

    /// Writes a save the core accepted, as the board's main loop does
    /// after `poll` (the emulator does not stall for the erase).
    fn run_master_save(&mut self, now_us: u64) {
        let Some(cfg) = self.master.take_master_save() else {
            return;
        };
        let result = navi_store::save_master(&mut *self.flash, &cfg)
            .map(|_| ())
            .map_err(|e| match e {
                navi_store::StoreError::Flash(_) => MasterSaveError::Flash,
                navi_store::StoreError::Refused(_) => MasterSaveError::Refused,
                _ => MasterSaveError::Other,
            });
        self.master.master_save_done(result, now_us);
    }

    /// Presses the board's E-stop button from `at_ns` of emulated time on
    /// (`None`: released from now on).
    pub fn set_estop_button(&mut self, at_ns: Option<u64>) {
        self.estop_button_at_ns = at_ns;
    }

    /// Whether the E-stop button is pressed at `now_ns`.
    pub fn estop_button_pressed(&self, now_ns: u64) -> bool {
        self.estop_button_at_ns.is_some_and(|t| now_ns >= t)
    }
}

impl LinkEndpoint for RealMaster {
    fn on_host_bytes(&mut self, bytes: &[u8], now_ns: u64) {
        self.master.on_host_bytes(bytes, now_ns / 1000);
    }

    fn poll_host_bytes(&mut self, out: &mut [u8]) -> usize {
        if self.pending.is_empty() {
            let mut frame = [0u8; MAX_LINK_FRAME];
            if let Some(n) = self.master.poll_tx(&mut frame) {
                self.pending.extend(frame.iter().take(n));
            }
        }
        let n = out.len().min(self.pending.len());
        for (slot, b) in out.iter_mut().zip(self.pending.drain(..n)) {
            *slot = b;
        }
        n
    }
}

impl<B: I2c> MasterCore<B> for RealMaster {
    fn poll(&mut self, bus: &mut B, now_ns: u64) -> u64 {
        let pressed = self.estop_button_pressed(now_ns);
        drive_estop_input(&mut self.master, pressed, now_ns / 1000);
        let wake_us = self.master.poll(bus, now_ns / 1000);
        self.run_master_save(now_ns / 1000);
        wake_us.saturating_mul(1000)
    }
}

/// The emulated arm with the real cores.
pub type EmulatedArm = ArmEngine<RealJoint, RealMaster>;

impl ArmEngine<RealJoint, RealMaster> {
    /// Builds the arm: `config.joints` joints with the firmware defaults,
    /// physics from `config.joint_params` (stepper polarity forced to what
    /// the joint firmware drives; a reversed motor is a fault to inject,
    /// [`crate::physics::JointFaults::reversed_motor`]), the protocol
    /// crate's 400 kHz timing.
    pub fn new(config: ArmConfig) -> Result<Self, ArmError> {
        let mut cfg = MasterConfig::default_arm(EMULATOR_BUILD_ID);
        cfg.joint_addrs.truncate(config.joints);
        Self::with_master_config(config, cfg)
    }

    /// As [`ArmEngine::new`], with the master core configured by `master`
    /// (e.g. another cycle rate); the bus runs at `master.bus_hz` and the
    /// master must drive exactly `config.joints` joints.
    pub fn with_master_config(config: ArmConfig, master: MasterConfig) -> Result<Self, ArmError> {
        let mut config = config;
        // The joint core's step generator assumes its ISR runs at STEP_TICK_HZ.
        if config.periods.step_ns != u64::from(navi_joint::controller::STEP_TICK_US) * 1000 {
            return Err(ArmError::Periods(
                "step_ns must equal the joint firmware's step-tick period (10 us)",
            ));
        }
        let n = config.joints;
        let max = navi_protocol::MAX_JOINTS;
        if n == 0 || n > max {
            return Err(ArmError::JointCount { joints: n, max });
        }
        if master.joint_addrs.len() != n {
            return Err(ArmError::Core(format!(
                "the master configuration names {} joints, the arm has {n}",
                master.joint_addrs.len()
            )));
        }
        let timing = BusTiming::for_clock_hz(master.bus_hz)
            .map_err(|e| ArmError::Core(format!("bus clock: {e}")))?;
        let mut params = config.joint_params.clone();
        params.resize(n.max(params.len()), JointParams::DEFAULT);
        for p in &mut params {
            p.polarity = JOINT_POLARITY;
        }
        config.joint_params = params;
        let mut master = RealMaster::with_config(master)?;
        master.set_estop_button(config.faults.estop_button_at_ns);
        ArmEngine::build(
            &config,
            Box::new(ProtocolTiming(timing)),
            |i, io| Ok(RealJoint::new(i, io)),
            master,
            joint_encoder_frame,
        )
    }
}
