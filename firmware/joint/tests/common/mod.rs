//! A simulated joint for controller tests: the stepper moves the shaft only
//! when the clutch is physically locked and the brake released; brake
//! motors follow a simple current model (inrush, running, stall on the
//! drum); the encoder reports the shaft angle.
#![allow(dead_code)]

use std::cell::RefCell;
use std::rc::Rc;

use embedded_hal::digital::{ErrorType as PinErrorType, OutputPin};
use embedded_hal::spi::{ErrorType as SpiErrorType, Operation, SpiDevice};
use navi_joint::brake::{BrakeUnit, CurrentSense, HBridge};
use navi_joint::config::JointConfig;
use navi_joint::controller::{JointController, JointHardware};
use navi_joint::encoder::{encode_frame, joint_counts_to_raw};
use navi_joint::ramp::StepOutput;
use navi_joint::time::Ticks;
use navi_protocol::i2c::{GeneralCall, JointCommand, JointReply};

/// Brake slider travel from released to shoes-on-drum.
pub const TRAVEL_MS: u32 = 200;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum HDrive {
    #[default]
    Coast,
    Fwd,
    Rev,
}

#[derive(Debug, Default, Clone, Copy)]
pub struct Unit {
    pub drive: HDrive,
    pub drive_ms: u32,
    /// 0 = released, TRAVEL_MS = locked.
    pub travel_ms: u32,
    /// The drive current plateaus here (a weak or jammed unit; fault
    /// injection): applies only while the bridge drives, off reads 0.
    pub current_override: Option<u16>,
    /// The sense amplifier reads this whatever the motor does (stuck).
    pub sense_stuck_ma: Option<u16>,
    /// The ADC read of this unit fails.
    pub adc_fails: bool,
    /// The H-bridge pins of this unit fail to switch.
    pub bridge_fails: bool,
}

impl Unit {
    pub fn locked(&self) -> bool {
        self.travel_ms >= TRAVEL_MS
    }
    pub fn released(&self) -> bool {
        self.travel_ms == 0
    }
    fn current_ma(&self) -> u16 {
        if let Some(c) = self.sense_stuck_ma {
            return c;
        }
        match self.drive {
            HDrive::Coast => 0,
            _ if self.current_override.is_some() => self.current_override.unwrap_or(0),
            _ if self.drive_ms < 10 => 2000,
            HDrive::Fwd if self.locked() => 1000,
            _ => 150,
        }
    }
}

#[derive(Debug, Default)]
pub struct Plant {
    pub now_ms: u64,
    pub usteps: i64,
    pub dir_high: bool,
    pub step_high: bool,
    pub enabled: bool,
    pub units: [Unit; 2],
    /// Steps to swallow (missed steps).
    pub skip_steps: u32,
    /// Step edges while the drive train was not coupled and free.
    pub violations: u32,
    pub step_edges: u64,
    pub encoder_error: bool,
    /// Offset added to the next encoder reads only (a glitch), counts; one
    /// read each, consumed front first.
    pub glitch_counts: Vec<i16>,
    /// The encoder's data line reads this byte throughout (0x00: dead
    /// MISO held low; 0xFF: floating high).
    pub encoder_line_stuck: Option<u8>,
    /// Writes to these pins fail (Step, Dir, Enable).
    pub pin_fails: [bool; 3],
    /// The shaft is turned by an outside load (usteps added per ms, only
    /// while the brake is not locked): an overload back-driving the stepper.
    pub back_drive_usteps_per_ms: i64,
}

/// The error every fallible double returns (a failed pin write, ADC read
/// or SPI transfer).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SimError;

impl embedded_hal::digital::Error for SimError {
    fn kind(&self) -> embedded_hal::digital::ErrorKind {
        embedded_hal::digital::ErrorKind::Other
    }
}

impl embedded_hal::spi::Error for SimError {
    fn kind(&self) -> embedded_hal::spi::ErrorKind {
        embedded_hal::spi::ErrorKind::Other
    }
}

impl Plant {
    pub fn angle_counts(&self, cfg: &JointConfig) -> i16 {
        cfg.motor.usteps_to_counts(self.usteps) as i16
    }
    /// One millisecond of brake mechanics.
    pub fn advance_ms(&mut self) {
        self.now_ms += 1;
        if !self.units[1].locked() {
            self.usteps += self.back_drive_usteps_per_ms;
        }
        for u in &mut self.units {
            match u.drive {
                HDrive::Fwd => u.travel_ms = (u.travel_ms + 1).min(TRAVEL_MS),
                HDrive::Rev => u.travel_ms = u.travel_ms.saturating_sub(1),
                HDrive::Coast => {}
            }
            if u.drive != HDrive::Coast {
                u.drive_ms += 1;
            }
        }
    }
}

pub type Shared = Rc<RefCell<Plant>>;

pub struct Spi(pub Shared, pub JointConfig);
impl SpiErrorType for Spi {
    type Error = SimError;
}
impl SpiDevice for Spi {
    fn transaction(&mut self, ops: &mut [Operation<'_, u8>]) -> Result<(), SimError> {
        let mut p = self.0.borrow_mut();
        let glitch = if p.glitch_counts.is_empty() {
            0
        } else {
            p.glitch_counts.remove(0)
        };
        let counts = p.angle_counts(&self.1).wrapping_add(glitch);
        let raw = joint_counts_to_raw(counts, &self.1.encoder);
        let frame = match p.encoder_line_stuck {
            Some(b) => [b; 3],
            None => encode_frame(raw, p.encoder_error),
        };
        for op in ops {
            if let Operation::TransferInPlace(buf) = op {
                for (b, f) in buf.iter_mut().zip(frame) {
                    *b = f;
                }
            }
        }
        Ok(())
    }
}

#[derive(Clone, Copy, Debug)]
pub enum PinId {
    Step,
    Dir,
    Enable,
}

pub struct Pin(pub Shared, pub PinId);
impl Pin {
    fn fails(&self, p: &Plant) -> bool {
        p.pin_fails[self.1 as usize]
    }
}
impl PinErrorType for Pin {
    type Error = SimError;
}
impl OutputPin for Pin {
    fn set_low(&mut self) -> Result<(), SimError> {
        let mut p = self.0.borrow_mut();
        if self.fails(&p) {
            return Err(SimError);
        }
        match self.1 {
            PinId::Step => p.step_high = false,
            PinId::Dir => p.dir_high = false,
            PinId::Enable => p.enabled = false,
        }
        Ok(())
    }
    fn set_high(&mut self) -> Result<(), SimError> {
        let mut p = self.0.borrow_mut();
        if self.fails(&p) {
            return Err(SimError);
        }
        match self.1 {
            PinId::Step => {
                if !p.step_high {
                    p.step_edges += 1;
                    let coupled = p.units[0].locked() && p.units[1].released() && p.enabled;
                    if !coupled {
                        p.violations += 1;
                    } else if p.skip_steps > 0 {
                        p.skip_steps -= 1;
                    } else {
                        p.usteps += if p.dir_high { 1 } else { -1 };
                    }
                }
                p.step_high = true;
            }
            PinId::Dir => p.dir_high = true,
            PinId::Enable => p.enabled = true,
        }
        Ok(())
    }
}

pub struct Bridge(pub Shared, pub usize);
impl Bridge {
    fn set(&mut self, d: HDrive) -> Result<(), SimError> {
        let mut p = self.0.borrow_mut();
        let u = &mut p.units[self.1];
        if u.bridge_fails {
            return Err(SimError);
        }
        if u.drive != d {
            u.drive = d;
            u.drive_ms = 0;
        }
        Ok(())
    }
}
impl HBridge for Bridge {
    type Error = SimError;
    fn forward(&mut self) -> Result<(), SimError> {
        self.set(HDrive::Fwd)
    }
    fn reverse(&mut self) -> Result<(), SimError> {
        self.set(HDrive::Rev)
    }
    fn coast(&mut self) -> Result<(), SimError> {
        self.set(HDrive::Coast)
    }
}

pub struct Adc(pub Shared);
impl CurrentSense for Adc {
    type Error = SimError;
    fn read_ma(&mut self, unit: BrakeUnit) -> Result<u16, SimError> {
        let i = match unit {
            BrakeUnit::Clutch => 0,
            BrakeUnit::Brake => 1,
        };
        let p = self.0.borrow();
        let u = &p.units[i];
        if u.adc_fails {
            return Err(SimError);
        }
        Ok(u.current_ma())
    }
}

pub type Ctrl = JointController<Spi, Pin, Pin, Pin, Bridge, Adc>;

/// Controller plus plant, driven at 100 step ticks and one poll per ms.
pub struct Rig {
    pub plant: Shared,
    pub ctrl: Ctrl,
    pub cfg: JointConfig,
    pub addr: u8,
    /// Tick (10 us units, since rig start) of every StepHigh.
    pub step_ticks: Vec<u64>,
    pub tick: u64,
    /// Call a no-op READ_STATUS every this many ms to feed the watchdog.
    pub keepalive_ms: Option<u64>,
}

impl Rig {
    pub fn new(cfg: JointConfig) -> Self {
        let plant: Shared = Rc::new(RefCell::new(Plant::default()));
        // Both units start released, joint at 0.
        let hw = JointHardware {
            encoder: Spi(plant.clone(), cfg),
            step: Pin(plant.clone(), PinId::Step),
            dir: Pin(plant.clone(), PinId::Dir),
            enable: Pin(plant.clone(), PinId::Enable),
            clutch: Bridge(plant.clone(), 0),
            brake: Bridge(plant.clone(), 1),
            current: Adc(plant.clone()),
        };
        let ctrl = JointController::new(cfg, hw, Ticks::ZERO);
        Rig {
            plant,
            ctrl,
            cfg,
            addr: cfg.i2c_address,
            step_ticks: Vec::new(),
            tick: 0,
            keepalive_ms: Some(100),
        }
    }

    pub fn now(&self) -> Ticks {
        Ticks::from_ms(self.plant.borrow().now_ms)
    }

    /// One millisecond: 100 step ticks then a poll.
    pub fn ms(&mut self) {
        for _ in 0..100 {
            self.tick += 1;
            if self.ctrl.step_tick() == StepOutput::StepHigh {
                self.step_ticks.push(self.tick);
            }
        }
        self.plant.borrow_mut().advance_ms();
        let now = self.now();
        if let Some(k) = self.keepalive_ms {
            if (now.as_us() / 1000).is_multiple_of(k) {
                self.command(JointCommand::ReadStatus);
            }
        }
        self.ctrl.poll(now);
    }

    pub fn run_ms(&mut self, n: u64) {
        for _ in 0..n {
            self.ms();
        }
    }

    /// Runs until `done` or `max_ms`; returns ms taken.
    pub fn run_until(&mut self, max_ms: u64, done: impl Fn(&Rig) -> bool) -> Option<u64> {
        for i in 0..max_ms {
            if done(self) {
                return Some(i);
            }
            self.ms();
        }
        None
    }

    pub fn write_raw(&mut self, general_call: bool, bytes: &[u8]) {
        self.ctrl.i2c_address_matched(general_call, false);
        for b in bytes {
            self.ctrl.i2c_byte_written(*b);
        }
        let now = self.now();
        self.ctrl.i2c_stop(now);
    }

    pub fn read_raw(&mut self, n: usize) -> Vec<u8> {
        self.ctrl.i2c_address_matched(false, true);
        let v = (0..n).map(|_| self.ctrl.i2c_byte_requested()).collect();
        let now = self.now();
        self.ctrl.i2c_stop(now);
        v
    }

    /// Writes `cmd`, reads its reply.
    pub fn command(&mut self, cmd: JointCommand) -> JointReply {
        let f = cmd.encode(self.addr);
        self.write_raw(false, &f);
        let bytes = self.read_raw(cmd.reply_len());
        JointReply::decode(cmd.reply_kind(), self.addr, &bytes).expect("reply decodes")
    }

    pub fn general(&mut self, call: GeneralCall) {
        let f = call.encode();
        self.write_raw(true, &f);
    }

    pub fn read_latched(&mut self) -> navi_protocol::i2c::LatchedReply {
        let bytes = self.read_raw(navi_protocol::i2c::LatchedReply::LEN);
        navi_protocol::i2c::LatchedReply::decode(self.addr, &bytes).expect("latched decodes")
    }
}
