//! On-target test of the joint firmware core: the ramp planner and step
//! generator, the brake state machine, the frame codec and the whole
//! controller on a simulated joint, run on a Cortex-M4 (QEMU mps2-an386)
//! with semihosting output. Ends with `N passed, M failed` and exits
//! non-zero on any failure. Started by `cargo xtask qemu-test`.
//!
//! # Instruction counts
//! QEMU runs with `-icount shift=0`: the virtual clock advances exactly
//! 2^0 = 1 ns per executed instruction, and SysTick (processor clock
//! source) counts virtual time. So SysTick counts are instruction counts
//! times a constant; the constant is measured, not assumed, by timing
//! `cortex_m::asm::delay(n)`, whose loop is exactly `2 (n + 1)`
//! instructions (`subs` + `bne`). Loop and measurement overhead is measured
//! with an empty body and subtracted. QEMU counts instructions, not cycles:
//! a real M4 spends more cycles (wait states, pipeline refills on
//! branches), so treat the figures as a lower bound on cycles.
//!
//! # Masked windows
//! The board's budget (issue 10): the step interrupt may be masked for at
//! most 2 us, 190 instructions at 96 MHz if one instruction took one cycle
//! (the assumption behind every figure here). Two figures per core entry
//! ("path": poll, each I2C event, PREPARE planned and infeasible, LATCH):
//! - `masked_before_<path>`: the path's own length, which is how long the
//!   old board (every entry in one PRIMASK critical section) kept the step
//!   tick masked;
//! - `masked_<path>`: measured with the board's arrangement: SysTick as the
//!   step interrupt at the highest priority every 960 instructions (the
//!   10 us tick at 96 MHz), each path run in thread mode under the core's
//!   BASEPRI lock (ceiling = the I2C priority), while a scripted session
//!   (activate, moves, LATCH every ms, READ_STATUS, infeasible PREPAREs,
//!   STOP) runs; the figure is the largest delay, from the tick's due time
//!   to its handler, seen while that path ran (SysTick resolution: 40
//!   instructions; exception entry included). The bench fails if any is
//!   over budget, or if the step ISR's worst tick is.
#![no_std]
#![no_main]

use core::cell::RefCell;
use core::convert::Infallible;
use core::hint::black_box;
use core::sync::atomic::{AtomicU32, Ordering};

use cortex_m::peripheral::scb::SystemHandler;
use cortex_m::peripheral::syst::SystClkSource;
use cortex_m::peripheral::SYST;
use cortex_m_rt::{entry, exception};
use cortex_m_semihosting::{debug, hprintln};
use embedded_hal::digital::{ErrorType as PinErrorType, OutputPin};
use embedded_hal::spi::{ErrorType as SpiErrorType, Operation, SpiDevice};
use navi_joint::brake::{
    BrakeCommand, BrakeEvent, BrakeFault, BrakeSm, BrakeUnit, CurrentSense, HBridge,
};
use navi_joint::controller::{JointController, JointHardware};
use navi_joint::encoder::{decode_frame, encode_frame, joint_counts_to_raw, EncoderError};
use navi_joint::ramp::step::{SharedStep, StepChannel, StepClock, StepIsr, StepPort};
use navi_joint::ramp::{self, MotionLimits, PlanError, StepGen, StepOutput};
use navi_joint::{JointConfig, Ticks};
use navi_protocol::i2c::{
    BrakeAction, CommandReply, CommandResult, ConfigItem, FrameError, GeneralCall, JointCommand,
    JointMode, JointReply, JointState, LatchedReply, LatchedStatus,
};

type TestResult = Result<(), &'static str>;
type Test = (&'static str, fn() -> TestResult);
type Bench = (&'static str, fn(&mut Clock) -> TestResult);

macro_rules! check {
    ($cond:expr, $msg:expr) => {
        if !$cond {
            return Err($msg);
        }
    };
}

const CFG: JointConfig = JointConfig::DEFAULT;

fn limits() -> MotionLimits {
    MotionLimits {
        max_speed_usteps_per_s: CFG.max_speed_usteps_per_s(),
        max_accel_usteps_per_s2: CFG.max_accel_usteps_per_s2(),
    }
}

/// Runs a profile; returns (steps, tick of last StepHigh, tick of Done).
fn run_profile(p: &ramp::Profile) -> (u32, u32, u32) {
    let mut g = StepGen::new();
    g.start(p);
    let (mut steps, mut last) = (0, 0);
    for t in 1..=p.total_ticks + 3 {
        match g.step_tick() {
            StepOutput::StepHigh => {
                steps += 1;
                last = t;
            }
            StepOutput::Done => return (steps, last, t),
            _ => {}
        }
    }
    (steps, last, u32::MAX)
}

// ---- ramp -------------------------------------------------------------

fn ramp_arrives_at_t() -> TestResult {
    let p = ramp::plan(4444, 2000, &limits()).map_err(|_| "plan failed")?;
    let (steps, last, done) = run_profile(&p);
    check!(steps == 4444, "wrong step count");
    check!(last == 200_000, "last step not on tick N");
    check!(done == 200_001, "done not one tick after");
    Ok(())
}

fn ramp_pseudo_random_profiles() -> TestResult {
    // Same checks as the host property test, on a fixed LCG sequence.
    let lim = limits();
    let mut x: u32 = 0x1234_5678;
    let mut next = move || {
        x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
        x >> 8
    };
    for _ in 0..12 {
        let d = next() % 6000;
        let ms = (next() % 1500 + 1) as u16;
        match ramp::plan(d, ms, &lim) {
            Ok(p) => {
                check!(
                    p.peak_speed_usteps_per_s() <= lim.max_speed_usteps_per_s as u64,
                    "speed limit"
                );
                check!(
                    p.accel_usteps_per_s2() <= lim.max_accel_usteps_per_s2 as u64 + 1,
                    "accel limit"
                );
                let (steps, last, _) = run_profile(&p);
                check!(steps == d, "profile steps");
                check!(d == 0 || last == p.total_ticks, "profile arrival");
            }
            Err(PlanError::TooFast {
                min_duration_ms, ..
            }) => {
                check!(min_duration_ms > ms, "min below request");
                check!(
                    ramp::plan(d, min_duration_ms, &lim).is_ok(),
                    "min infeasible"
                );
            }
            Err(_) => return Err("unexpected plan error"),
        }
    }
    Ok(())
}

fn ramp_infeasible_reports_min() -> TestResult {
    match ramp::plan(20_000, 1000, &limits()) {
        Err(PlanError::TooFast {
            min_duration_ms, ..
        }) => {
            check!(
                ramp::plan(20_000, min_duration_ms, &limits()).is_ok(),
                "min not ok"
            );
            check!(
                ramp::plan(20_000, min_duration_ms - 1, &limits()).is_err(),
                "min-1 ok"
            );
            Ok(())
        }
        _ => Err("expected TooFast"),
    }
}

// ---- brake ------------------------------------------------------------

fn locking_curve(t_ms: u64) -> u16 {
    match t_ms {
        0..=10 => 2000,
        11..=299 => 150,
        300..=399 => 150 + ((t_ms - 300) * 9) as u16,
        _ => 1050,
    }
}

fn run_brake(sm: &mut BrakeSm, f: impl Fn(u64) -> u16) -> Option<(u64, BrakeEvent)> {
    for t in 0..3000 {
        let r = sm.wants_current().then(|| f(t));
        if let Some(e) = sm.poll(Ticks::from_ms(t), r, &CFG.brakes[0], &CFG.brake_timing) {
            return Some((t, e));
        }
    }
    None
}

fn brake_lock_on_threshold() -> TestResult {
    let mut sm = BrakeSm::new();
    sm.command(BrakeCommand::Lock, Ticks::ZERO)
        .map_err(|_| "cmd")?;
    check!(
        // The threshold (600 mA) is crossed at 350 ms; a lock is believed
        // after three consecutive samples at or above it (brake.rs).
        run_brake(&mut sm, locking_curve) == Some((352, BrakeEvent::Locked)),
        "not locked at 352 ms"
    );
    Ok(())
}

fn brake_faults() -> TestResult {
    let mut sm = BrakeSm::new();
    sm.command(BrakeCommand::Lock, Ticks::ZERO)
        .map_err(|_| "cmd")?;
    check!(
        run_brake(&mut sm, |_| 150)
            == Some((
                1500,
                BrakeEvent::Fault(BrakeFault::Timeout { peak_ma: 150 })
            )),
        "timeout"
    );
    sm.clear();
    sm.command(BrakeCommand::Lock, Ticks::ZERO)
        .map_err(|_| "cmd")?;
    check!(
        run_brake(&mut sm, |_| 0) == Some((130, BrakeEvent::Fault(BrakeFault::ZeroCurrent))),
        "zero current"
    );
    sm.clear();
    sm.command(BrakeCommand::Lock, Ticks::ZERO)
        .map_err(|_| "cmd")?;
    check!(
        run_brake(&mut sm, |t| if t < 60 { 100 } else { 1600 })
            == Some((60, BrakeEvent::Fault(BrakeFault::OverCurrent { ma: 1600 }))),
        "over-current"
    );
    Ok(())
}

fn brake_calibration() -> TestResult {
    let mut sm = BrakeSm::new();
    sm.command(BrakeCommand::Calibrate, Ticks::ZERO)
        .map_err(|_| "cmd")?;
    match run_brake(&mut sm, locking_curve) {
        Some((
            _,
            BrakeEvent::Calibrated {
                threshold_ma,
                peak_ma,
                running_ma,
            },
        )) => {
            check!(running_ma == 150 && peak_ma == 1050, "running/peak");
            check!(threshold_ma == 825, "threshold");
            Ok(())
        }
        _ => Err("no calibration"),
    }
}

// ---- codec ------------------------------------------------------------

fn codec_round_trip_and_rejects() -> TestResult {
    let cmds = [
        JointCommand::PrepareMove {
            target_counts: 30_000,
            duration_ms: 1500,
            move_id: 7,
        },
        JointCommand::SetBrake {
            unit: BrakeUnit::Brake,
            action: BrakeAction::Lock,
        },
        JointCommand::SetMode {
            mode: JointMode::Passive,
        },
        JointCommand::ReadLatched,
        JointCommand::ReadStatus,
        JointCommand::Configure {
            item: ConfigItem::WatchdogMs,
            value: 250,
        },
        JointCommand::CalibrateBrake {
            unit: BrakeUnit::Clutch,
        },
        JointCommand::Identify,
        JointCommand::ClearFault,
    ];
    for cmd in cmds {
        let f = cmd.encode(0x21);
        check!(JointCommand::decode(0x21, &f) == Ok(cmd), "round trip");
        // Every single-bit flip is rejected.
        for bit in 0..f.len() * 8 {
            let mut g = f.clone();
            g[bit / 8] ^= 1 << (bit % 8);
            check!(JointCommand::decode(0x21, &g).is_err(), "bit flip accepted");
        }
        check!(
            JointCommand::decode(0x22, &f).is_err(),
            "wrong address accepted"
        );
    }
    for gc in [
        GeneralCall::Latch { sample_seq: 3 },
        GeneralCall::Start { move_id: 9 },
        GeneralCall::Stop,
        GeneralCall::Estop,
    ] {
        check!(GeneralCall::decode(&gc.encode()) == Ok(gc), "gc round trip");
    }
    let r = LatchedReply {
        angle_counts: 1234,
        status: LatchedStatus::new(5).with_encoder_ok(true),
    };
    check!(
        LatchedReply::decode(0x21, &r.encode(0x21)) == Ok(r),
        "latched"
    );
    check!(
        matches!(
            JointCommand::decode(0x21, &[0x20, 1]),
            Err(FrameError::BadPec { .. })
        ),
        "short frame"
    );
    Ok(())
}

fn encoder_frame_parity() -> TestResult {
    for raw in [0u16, 1, 0x8000, 0xFFFF, 4321] {
        let f = encode_frame(raw, false);
        check!(decode_frame(f) == Ok(raw), "encoder round trip");
        let mut g = f;
        g[0] ^= 0x10;
        check!(decode_frame(g) == Err(EncoderError::Parity), "parity");
    }
    Ok(())
}

// ---- controller on a simulated joint ----------------------------------

const TRAVEL_MS: u32 = 200;

#[derive(Clone, Copy, Default)]
struct Unit {
    drive: i8,
    drive_ms: u32,
    travel_ms: u32,
}

impl Unit {
    fn locked(&self) -> bool {
        self.travel_ms >= TRAVEL_MS
    }
    fn current_ma(&self) -> u16 {
        match self.drive {
            0 => 0,
            _ if self.drive_ms < 10 => 2000,
            1 if self.locked() => 1000,
            _ => 150,
        }
    }
}

#[derive(Default)]
struct Plant {
    usteps: i64,
    dir_high: bool,
    step_high: bool,
    enabled: bool,
    units: [Unit; 2],
    violations: u32,
    edges: u32,
}

impl Plant {
    fn advance_ms(&mut self) {
        for u in &mut self.units {
            match u.drive {
                1 => u.travel_ms = (u.travel_ms + 1).min(TRAVEL_MS),
                -1 => u.travel_ms = u.travel_ms.saturating_sub(1),
                _ => {}
            }
            if u.drive != 0 {
                u.drive_ms += 1;
            }
        }
    }
}

struct Spi<'a>(&'a RefCell<Plant>);
impl SpiErrorType for Spi<'_> {
    type Error = Infallible;
}
impl SpiDevice for Spi<'_> {
    fn transaction(&mut self, ops: &mut [Operation<'_, u8>]) -> Result<(), Infallible> {
        let counts = CFG.motor.usteps_to_counts(self.0.borrow().usteps) as i16;
        let frame = encode_frame(joint_counts_to_raw(counts, &CFG.encoder), false);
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

struct Pin<'a>(&'a RefCell<Plant>, u8);
impl PinErrorType for Pin<'_> {
    type Error = Infallible;
}
impl OutputPin for Pin<'_> {
    fn set_low(&mut self) -> Result<(), Infallible> {
        let mut p = self.0.borrow_mut();
        match self.1 {
            0 => p.step_high = false,
            1 => p.dir_high = false,
            _ => p.enabled = false,
        }
        Ok(())
    }
    fn set_high(&mut self) -> Result<(), Infallible> {
        let mut p = self.0.borrow_mut();
        match self.1 {
            0 => {
                if !p.step_high {
                    p.edges += 1;
                    if p.units[0].locked() && p.units[1].travel_ms == 0 && p.enabled {
                        p.usteps += if p.dir_high { 1 } else { -1 };
                    } else {
                        p.violations += 1;
                    }
                }
                p.step_high = true;
            }
            1 => p.dir_high = true,
            _ => p.enabled = true,
        }
        Ok(())
    }
}

struct Bridge<'a>(&'a RefCell<Plant>, usize);
impl Bridge<'_> {
    fn set(&mut self, d: i8) -> Result<(), Infallible> {
        let mut p = self.0.borrow_mut();
        if let Some(u) = p.units.get_mut(self.1) {
            if u.drive != d {
                u.drive = d;
                u.drive_ms = 0;
            }
        }
        Ok(())
    }
}
impl HBridge for Bridge<'_> {
    type Error = Infallible;
    fn forward(&mut self) -> Result<(), Infallible> {
        self.set(1)
    }
    fn reverse(&mut self) -> Result<(), Infallible> {
        self.set(-1)
    }
    fn coast(&mut self) -> Result<(), Infallible> {
        self.set(0)
    }
}

struct Adc<'a>(&'a RefCell<Plant>);
impl CurrentSense for Adc<'_> {
    type Error = Infallible;
    fn read_ma(&mut self, unit: BrakeUnit) -> Result<u16, Infallible> {
        let i = match unit {
            BrakeUnit::Clutch => 0,
            BrakeUnit::Brake => 1,
        };
        Ok(self.0.borrow().units[i].current_ma())
    }
}

type Ctrl<'a> = JointController<Spi<'a>, Pin<'a>, Pin<'a>, Pin<'a>, Bridge<'a>, Adc<'a>>;

struct Rig<'a> {
    plant: &'a RefCell<Plant>,
    ctrl: Ctrl<'a>,
    now_ms: u64,
    tick: u32,
    last_step_tick: u32,
}

impl<'a> Rig<'a> {
    fn new(plant: &'a RefCell<Plant>) -> Self {
        let hw = JointHardware {
            encoder: Spi(plant),
            step: Pin(plant, 0),
            dir: Pin(plant, 1),
            enable: Pin(plant, 2),
            clutch: Bridge(plant, 0),
            brake: Bridge(plant, 1),
            current: Adc(plant),
        };
        Rig {
            plant,
            ctrl: JointController::new(CFG, hw, Ticks::ZERO),
            now_ms: 0,
            tick: 0,
            last_step_tick: 0,
        }
    }
    fn now(&self) -> Ticks {
        Ticks::from_ms(self.now_ms)
    }
    fn ms(&mut self) {
        for _ in 0..100 {
            self.tick += 1;
            if self.ctrl.step_tick() == StepOutput::StepHigh {
                self.last_step_tick = self.tick;
            }
        }
        self.plant.borrow_mut().advance_ms();
        self.now_ms += 1;
        if self.now_ms.is_multiple_of(100) {
            // Keep the watchdog fed like the master's cycle would.
            self.general(GeneralCall::Latch {
                sample_seq: self.now_ms as u8,
            });
        }
        let now = self.now();
        self.ctrl.poll(now);
    }
    fn run_until(&mut self, max_ms: u32, f: impl Fn(&Self) -> bool) -> bool {
        for _ in 0..max_ms {
            if f(self) {
                return true;
            }
            self.ms();
        }
        false
    }
    fn write(&mut self, gc: bool, bytes: &[u8]) {
        self.ctrl.i2c_address_matched(gc, false);
        for b in bytes {
            self.ctrl.i2c_byte_written(*b);
        }
        let now = self.now();
        self.ctrl.i2c_stop(now);
    }
    fn command(&mut self, cmd: JointCommand) -> Option<JointReply> {
        let addr = self.ctrl.i2c_address();
        self.write(false, &cmd.encode(addr));
        self.ctrl.i2c_address_matched(false, true);
        let mut buf = [0u8; 16];
        let n = cmd.reply_len().min(buf.len());
        for b in buf.iter_mut().take(n) {
            *b = self.ctrl.i2c_byte_requested();
        }
        let now = self.now();
        self.ctrl.i2c_stop(now);
        JointReply::decode(cmd.reply_kind(), addr, &buf[..n]).ok()
    }
    fn general(&mut self, gc: GeneralCall) {
        self.write(true, &gc.encode());
    }
}

fn accepted(r: Option<JointReply>) -> bool {
    matches!(
        r,
        Some(JointReply::Command(CommandReply {
            result: CommandResult::Accepted,
            ..
        }))
    )
}

fn controller_move_end_to_end() -> TestResult {
    let plant = RefCell::new(Plant::default());
    let mut rig = Rig::new(&plant);
    rig.ms();
    check!(
        accepted(rig.command(JointCommand::SetMode {
            mode: JointMode::Active
        })),
        "set mode"
    );
    check!(
        rig.run_until(3000, |r| r.ctrl.joint_state() == JointState::Active),
        "not active"
    );
    check!(
        accepted(rig.command(JointCommand::PrepareMove {
            target_counts: 1820,
            duration_ms: 1000,
            move_id: 1
        })),
        "prepare"
    );
    let start = rig.tick;
    rig.general(GeneralCall::Start { move_id: 1 });
    check!(
        rig.run_until(3000, |r| r.ctrl.joint_state() == JointState::Active),
        "move never ended"
    );
    check!(rig.last_step_tick == start + 100_000, "last step not at T");
    let angle = CFG.motor.usteps_to_counts(plant.borrow().usteps);
    check!((angle - 1820).abs() <= 1, "wrong final angle");
    check!(plant.borrow().violations == 0, "stepped while not coupled");
    // A retried START moves nothing.
    let edges = plant.borrow().edges;
    rig.general(GeneralCall::Start { move_id: 1 });
    for _ in 0..100 {
        rig.ms();
    }
    check!(plant.borrow().edges == edges, "moved twice");
    Ok(())
}

fn controller_bad_pec_never_moves() -> TestResult {
    let plant = RefCell::new(Plant::default());
    let mut rig = Rig::new(&plant);
    rig.ms();
    rig.command(JointCommand::SetMode {
        mode: JointMode::Active,
    });
    check!(
        rig.run_until(3000, |r| r.ctrl.joint_state() == JointState::Active),
        "not active"
    );
    let mut f = JointCommand::PrepareMove {
        target_counts: 500,
        duration_ms: 500,
        move_id: 2,
    }
    .encode(0x20);
    let last = f.len() - 1;
    f[last] ^= 0x40;
    rig.write(false, &f);
    rig.general(GeneralCall::Start { move_id: 2 });
    for _ in 0..700 {
        rig.ms();
    }
    check!(plant.borrow().edges == 0, "bad frame moved the joint");
    check!(rig.ctrl.counters().bad_pec == 1, "not counted");
    Ok(())
}

// ---- benchmarks -------------------------------------------------------

struct Clock {
    syst: SYST,
    /// Instructions per 1024 SysTick counts (fixed point, measured).
    insns_per_kcount: u64,
}

impl Clock {
    fn new(mut syst: SYST) -> Self {
        syst.set_clock_source(SystClkSource::Core);
        syst.set_reload(0x00FF_FFFF);
        syst.clear_current();
        syst.enable_counter();
        let mut c = Clock {
            syst,
            insns_per_kcount: 1024,
        };
        let n: u32 = 200_000;
        let counts = c.counts(|| cortex_m::asm::delay(n));
        let insns = 2 * (n as u64 + 1);
        c.insns_per_kcount = (insns * 1024).checked_div(counts as u64).unwrap_or(1024);
        c
    }

    /// SysTick counts spent in `f` (SysTick counts down, 24 bits).
    fn counts(&mut self, f: impl FnOnce()) -> u32 {
        let _ = &self.syst;
        let a = SYST::get_current();
        f();
        let b = SYST::get_current();
        a.wrapping_sub(b) & 0x00FF_FFFF
    }

    fn insns(&self, counts: u64) -> u64 {
        counts * self.insns_per_kcount / 1024
    }
}

fn bench(clock: &mut Clock) -> TestResult {
    let plant = RefCell::new(Plant::default());
    let mut rig = Rig::new(&plant);
    rig.ms();
    rig.command(JointCommand::SetMode {
        mode: JointMode::Active,
    });
    check!(
        rig.run_until(3000, |r| r.ctrl.joint_state() == JointState::Active),
        "not active"
    );
    rig.command(JointCommand::PrepareMove {
        target_counts: 5000,
        duration_ms: 4000,
        move_id: 1,
    });
    rig.general(GeneralCall::Start { move_id: 1 });
    for _ in 0..1500 {
        rig.ms(); // into the cruise phase
    }
    check!(rig.ctrl.joint_state() == JointState::Moving, "not moving");

    const N: u32 = 10_000;
    let empty = clock.counts(|| {
        for _ in 0..N {
            black_box(());
        }
    });
    let ctrl = &mut rig.ctrl;
    let total = clock.counts(|| {
        for _ in 0..N {
            black_box(ctrl.step_tick());
        }
    });
    let step_avg = clock.insns(total.saturating_sub(empty) as u64) / N as u64;
    // Worst single tick (SysTick resolution; pair overhead subtracted).
    let pair = clock.counts(|| {});
    let mut worst = 0u32;
    for _ in 0..2000 {
        let c = clock.counts(|| {
            black_box(ctrl.step_tick());
        });
        worst = worst.max(c.saturating_sub(pair));
    }
    let step_max = clock.insns(worst as u64);

    let mut gen = StepGen::new();
    let p = ramp::plan(100_000, 20_000, &limits()).map_err(|_| "plan")?;
    gen.start(&p);
    for _ in 0..500_000 {
        gen.step_tick();
    }
    let g = &mut gen;
    let total = clock.counts(|| {
        for _ in 0..N {
            black_box(g.step_tick());
        }
    });
    let gen_avg = clock.insns(total.saturating_sub(empty) as u64) / N as u64;

    const M: u32 = 1000;
    let now = rig.now();
    let ctrl = &mut rig.ctrl;
    let empty_m = clock.counts(|| {
        for _ in 0..M {
            black_box(now);
        }
    });
    let total = clock.counts(|| {
        for _ in 0..M {
            ctrl.poll(black_box(now));
        }
    });
    let poll_avg = clock.insns(total.saturating_sub(empty_m) as u64) / M as u64;

    let lim = limits();
    let total = clock.counts(|| {
        for _ in 0..100 {
            black_box(ramp::plan(black_box(4444), black_box(2000), &lim).ok());
        }
    });
    let plan_avg = clock.insns(total as u64) / 100;
    let total = clock.counts(|| {
        for _ in 0..10 {
            black_box(ramp::plan(black_box(20_000), black_box(1000), &lim).err());
        }
    });
    let reject_avg = clock.insns(total as u64) / 10;

    hprintln!(
        "bench calibration insns_per_1024_systick_counts {}",
        clock.insns_per_kcount
    );
    hprintln!("bench step_tick insns {}", step_avg);
    hprintln!("bench step_tick_max insns {}", step_max);
    hprintln!("bench stepgen_tick insns {}", gen_avg);
    hprintln!("bench poll insns {}", poll_avg);
    hprintln!("bench plan insns {}", plan_avg);
    hprintln!("bench plan_reject insns {}", reject_avg);
    check!(
        step_avg > 0 && poll_avg > step_avg,
        "implausible bench numbers"
    );
    check!(
        step_max <= STEP_ISR_BUDGET_INSNS,
        "step_tick worst call over 190 instructions"
    );
    Ok(())
}

// ---- masked windows ---------------------------------------------------

/// 2 us at 96 MHz, at one instruction per cycle.
const MASKED_BUDGET_INSNS: u64 = 190;
/// The step ISR's worst tick, same budget: while it runs it masks itself
/// and everything below it.
const STEP_ISR_BUDGET_INSNS: u64 = 190;
/// SysTick counts per step tick: 960 instructions (10 us at 96 MHz) at 40
/// instructions per count (checked against the calibration).
const TICK_PERIOD_COUNTS: u32 = 24;
/// The core lock's BASEPRI ceiling (the I2C priority); SysTick, the step
/// interrupt here, runs at priority 0 above it.
const CORE_CEILING: u8 = 0x80;

/// A core entry, as the board runs it (one poll, one I2C interrupt).
#[derive(Clone, Copy)]
enum Path {
    Idle,
    Poll,
    AddrWrite,
    ByteWritten,
    StopReadStatus,
    StopPrepare,
    StopPrepareInfeasible,
    StopLatch,
    StopStart,
    StopStopCall,
    AddrRead,
    ByteRequested,
    StopRead,
}

const PATHS: [(Path, &str); 12] = [
    (Path::Poll, "poll"),
    (Path::AddrWrite, "i2c_addr_write"),
    (Path::ByteWritten, "i2c_byte_written"),
    (Path::StopReadStatus, "i2c_stop_read_status"),
    (Path::StopPrepare, "i2c_stop_prepare"),
    (Path::StopPrepareInfeasible, "i2c_stop_prepare_infeasible"),
    (Path::StopLatch, "i2c_stop_latch"),
    (Path::StopStart, "i2c_stop_start"),
    (Path::StopStopCall, "i2c_stop_stop"),
    (Path::AddrRead, "i2c_addr_read"),
    (Path::ByteRequested, "i2c_byte_requested"),
    (Path::StopRead, "i2c_stop_after_read"),
];
const NPATHS: usize = 13;

/// Which path thread mode is in (read by the SysTick handler).
static CURRENT_PATH: AtomicU32 = AtomicU32::new(0);
/// Per path: the largest tick delay (SysTick counts) or length (counts).
static PATH_MAX: [AtomicU32; NPATHS] = [const { AtomicU32::new(0) }; NPATHS];
static TICKS: AtomicU32 = AtomicU32::new(0);

#[exception]
fn SysTick() {
    // Due when the counter hit 0; it reloads on the next count.
    let current = SYST::get_current();
    let late = if current == 0 {
        0
    } else {
        SYST::get_reload() + 1 - current
    };
    let path = CURRENT_PATH.load(Ordering::Relaxed) as usize;
    if let Some(m) = PATH_MAX.get(path) {
        m.fetch_max(late, Ordering::Relaxed);
    }
    let tick = TICKS.fetch_add(1, Ordering::Relaxed) + 1;
    // SAFETY: only this handler touches BOARD_ISR while it is Some (the
    // test fills it before enabling the tick and empties it after).
    if let Some(isr) = unsafe { &mut *BOARD_ISR.0.get() }.as_mut() {
        // Time in instructions: due time plus the measured delay.
        let now = isr.next_due().wrapping_add(late * 40);
        if isr.tick(&BOARD_CHANNEL, now) == StepOutput::StepHigh {
            BOARD_LAST_STEP_TICK.store(tick, Ordering::Relaxed);
        }
    }
}

/// How a session runs each path.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// No tick; record each path's length (the old global lock's window).
    Length,
    /// Tick on; paths under the BASEPRI ceiling lock (the board now).
    Basepri,
    /// Tick on; paths under PRIMASK (the board before): the control.
    Primask,
}

fn run_path<R>(mode: Mode, path: Path, f: impl FnOnce() -> R) -> R {
    CURRENT_PATH.store(path as u32, Ordering::Relaxed);
    let r = match mode {
        Mode::Length => {
            let a = SYST::get_current();
            let r = f();
            let b = SYST::get_current();
            let counts = a.wrapping_sub(b) & 0x00FF_FFFF;
            PATH_MAX[path as usize].fetch_max(counts, Ordering::Relaxed);
            r
        }
        Mode::Basepri => {
            cortex_m::register::basepri_max::write(CORE_CEILING);
            let r = f();
            // SAFETY: back to thread mode's level (no lock held).
            unsafe { cortex_m::register::basepri::write(0) };
            r
        }
        Mode::Primask => cortex_m::interrupt::free(|_| f()),
    };
    CURRENT_PATH.store(Path::Idle as u32, Ordering::Relaxed);
    r
}

fn bus_write(rig: &mut Rig<'_>, mode: Mode, gc: bool, bytes: &[u8], stop: Path) {
    run_path(mode, Path::AddrWrite, || {
        rig.ctrl.i2c_address_matched(gc, false)
    });
    for b in bytes {
        run_path(mode, Path::ByteWritten, || rig.ctrl.i2c_byte_written(*b));
    }
    let now = rig.now();
    run_path(mode, stop, || rig.ctrl.i2c_stop(now));
}

fn bus_command(rig: &mut Rig<'_>, mode: Mode, cmd: JointCommand, stop: Path) -> bool {
    let addr = rig.ctrl.i2c_address();
    bus_write(rig, mode, false, &cmd.encode(addr), stop);
    run_path(mode, Path::AddrRead, || {
        rig.ctrl.i2c_address_matched(false, true)
    });
    let mut buf = [0u8; 16];
    let n = cmd.reply_len().min(buf.len());
    for b in buf.iter_mut().take(n) {
        *b = run_path(mode, Path::ByteRequested, || rig.ctrl.i2c_byte_requested());
    }
    let now = rig.now();
    run_path(mode, Path::StopRead, || rig.ctrl.i2c_stop(now));
    accepted(JointReply::decode(cmd.reply_kind(), addr, &buf[..n]).ok())
}

/// One millisecond of the board: 100 step ticks (the emulated step ISR,
/// not a path), LATCH from the master, poll.
fn session_ms(rig: &mut Rig<'_>, mode: Mode) {
    for _ in 0..100 {
        rig.tick += 1;
        black_box(rig.ctrl.step_tick());
    }
    rig.plant.borrow_mut().advance_ms();
    rig.now_ms += 1;
    let latch = GeneralCall::Latch {
        sample_seq: rig.now_ms as u8,
    };
    bus_write(rig, mode, true, &latch.encode(), Path::StopLatch);
    if rig.now_ms.is_multiple_of(10) {
        bus_command(rig, mode, JointCommand::ReadStatus, Path::StopReadStatus);
    }
    let now = rig.now();
    run_path(mode, Path::Poll, || rig.ctrl.poll(now));
}

/// The scripted session: activate, then moves (one stopped early) with
/// infeasible PREPAREs between them.
fn masked_session(mode: Mode) -> TestResult {
    for m in &PATH_MAX {
        m.store(0, Ordering::Relaxed);
    }
    let plant = RefCell::new(Plant::default());
    let mut rig = Rig::new(&plant);
    rig.ms();
    rig.command(JointCommand::SetMode {
        mode: JointMode::Active,
    });
    check!(
        rig.run_until(3000, |r| r.ctrl.joint_state() == JointState::Active),
        "session: not active"
    );
    for round in 0..6u8 {
        let target = if round % 2 == 0 { 600 } else { 0 };
        // Within the angle limits, far too fast: planned, then the
        // bisection for the shortest feasible time (the longest path).
        let infeasible = JointCommand::PrepareMove {
            target_counts: 5000,
            duration_ms: 100 + round as u16,
            move_id: 100 + round,
        };
        check!(
            !bus_command(&mut rig, mode, infeasible, Path::StopPrepareInfeasible),
            "session: infeasible move accepted"
        );
        let prepare = JointCommand::PrepareMove {
            target_counts: target,
            duration_ms: 800,
            move_id: round + 1,
        };
        check!(
            bus_command(&mut rig, mode, prepare, Path::StopPrepare),
            "session: prepare refused"
        );
        let start = GeneralCall::Start { move_id: round + 1 };
        bus_write(&mut rig, mode, true, &start.encode(), Path::StopStart);
        let stop_at = if round == 5 { 300 } else { u32::MAX };
        for ms in 0..1000 {
            if ms == stop_at {
                bus_write(
                    &mut rig,
                    mode,
                    true,
                    &GeneralCall::Stop.encode(),
                    Path::StopStopCall,
                );
            }
            session_ms(&mut rig, mode);
        }
        check!(
            rig.ctrl.joint_state() == JointState::Active,
            "session: move did not end"
        );
    }
    check!(
        rig.ctrl.fault() == navi_protocol::i2c::FaultCode::None,
        "session: faulted"
    );
    Ok(())
}

/// Runs the session in `mode` with the step tick on (unless `Length`);
/// returns the per-path maxima in instructions.
fn masked_windows(clock: &mut Clock, mode: Mode) -> Result<[u64; NPATHS], &'static str> {
    // SAFETY: single-threaded set-up; SysTick has no other user now.
    let mut p = unsafe { cortex_m::Peripherals::steal() };
    if mode != Mode::Length {
        // SAFETY: priority 0 for the step interrupt, as on the board.
        unsafe { p.SCB.set_priority(SystemHandler::SysTick, 0) };
        p.SYST.set_reload(TICK_PERIOD_COUNTS - 1);
        p.SYST.clear_current();
        p.SYST.enable_interrupt();
    }
    TICKS.store(0, Ordering::Relaxed);
    let r = masked_session(mode);
    p.SYST.disable_interrupt();
    p.SYST.set_reload(0x00FF_FFFF);
    p.SYST.clear_current();
    r?;
    if mode != Mode::Length {
        check!(
            TICKS.load(Ordering::Relaxed) > 10_000,
            "step tick never ran"
        );
    }
    let pair = if mode == Mode::Length {
        clock.counts(|| {})
    } else {
        0
    };
    let mut out = [0u64; NPATHS];
    for (o, m) in out.iter_mut().zip(&PATH_MAX) {
        *o = clock.insns(m.load(Ordering::Relaxed).saturating_sub(pair) as u64);
    }
    Ok(out)
}

fn masked_bench(clock: &mut Clock) -> TestResult {
    check!(
        (clock.insns_per_kcount * TICK_PERIOD_COUNTS as u64 / 1024).abs_diff(960) <= 48,
        "SysTick is not 40 instructions per count: fix TICK_PERIOD_COUNTS"
    );
    // The lock is real: BASEPRI reads back what it was set to.
    cortex_m::register::basepri_max::write(CORE_CEILING);
    let basepri = cortex_m::register::basepri::read();
    // SAFETY: back to no masking.
    unsafe { cortex_m::register::basepri::write(0) };
    check!(basepri != 0, "BASEPRI not implemented");

    let before = masked_windows(clock, Mode::Length)?;
    let after = masked_windows(clock, Mode::Basepri)?;
    let primask = masked_windows(clock, Mode::Primask)?;
    let mut worst_after = 0;
    for (path, name) in PATHS {
        let i = path as usize;
        hprintln!("bench masked_before_{} insns {}", name, before[i]);
        hprintln!("bench masked_{} insns {}", name, after[i]);
        worst_after = worst_after.max(after[i]);
    }
    hprintln!("bench masked_window_max insns {}", worst_after);
    hprintln!(
        "bench masked_window_max_primask insns {}",
        primask.iter().max().copied().unwrap_or(0)
    );
    // The meter can fail: under PRIMASK the planning paths delay ticks
    // past the budget (by up to a period: a later tick merges).
    check!(
        primask[Path::StopPrepareInfeasible as usize] > MASKED_BUDGET_INSNS,
        "the masked-window meter does not see a PRIMASK window"
    );
    check!(
        worst_after <= MASKED_BUDGET_INSNS,
        "a path masks the step interrupt longer than 190 instructions"
    );
    Ok(())
}

/// The board's step ISR body: `StepIsr::tick` on a static channel, the
/// producer a `SharedStep`, mid-move (cruise) and at a profile start.
static BENCH_CHANNEL: StepChannel = StepChannel::new();

struct NullPin;
impl PinErrorType for NullPin {
    type Error = Infallible;
}
impl OutputPin for NullPin {
    fn set_low(&mut self) -> Result<(), Infallible> {
        Ok(())
    }
    fn set_high(&mut self) -> Result<(), Infallible> {
        Ok(())
    }
}

fn step_isr_bench(clock: &mut Clock) -> TestResult {
    let clk = StepClock::for_time_base(96_000_000);
    let mut isr = StepIsr::new(NullPin, clk, 0);
    let mut port = SharedStep::new(&BENCH_CHANNEL);
    port.set_permitted(true);
    let p = ramp::plan(100_000, 20_000, &limits()).map_err(|_| "plan")?;
    port.start(&p);
    let mut now = 0u32;
    for _ in 0..500_000 {
        isr.tick(&BENCH_CHANNEL, now);
        now = now.wrapping_add(clk.period);
    }
    check!(
        port.is_running() && port.steps_done() > 0,
        "isr not stepping"
    );
    const N: u32 = 10_000;
    let empty = clock.counts(|| {
        for _ in 0..N {
            black_box(());
        }
    });
    let ch = &BENCH_CHANNEL;
    let i = &mut isr;
    let total = clock.counts(|| {
        for _ in 0..N {
            black_box(i.tick(ch, black_box(now)));
            now = now.wrapping_add(clk.period);
        }
    });
    let avg = clock.insns(total.saturating_sub(empty) as u64) / N as u64;
    let pair = clock.counts(|| {});
    let mut worst = 0u32;
    for k in 0..3000u32 {
        if k % 1000 == 999 {
            // The rare paths: a new profile to pick up.
            port.start(&p);
        }
        let c = clock.counts(|| {
            black_box(i.tick(ch, black_box(now)));
        });
        now = now.wrapping_add(clk.period);
        worst = worst.max(c.saturating_sub(pair));
    }
    let worst = clock.insns(worst as u64);
    check!(!port.take_events().late_fault, "isr bench saw a late tick");
    hprintln!("bench step_isr insns {}", avg);
    hprintln!("bench step_isr_max insns {}", worst);
    check!(
        worst <= STEP_ISR_BUDGET_INSNS,
        "step ISR worst tick over 190 instructions"
    );
    Ok(())
}

// ---- the board's arrangement, with real pre-emption -------------------

/// The step output as on the board: the SysTick handler (the step
/// interrupt, every 960 instructions) runs a `StepIsr` on this channel
/// while thread mode runs poll and the I2C events; the shaft position is
/// an atomic the ISR's STEP pin moves.
static BOARD_CHANNEL: StepChannel = StepChannel::new();
static BOARD_ISR: IsrCell<StepIsr<BoardStepPin>> = IsrCell(core::cell::UnsafeCell::new(None));
static BOARD_USTEPS: AtomicU32 = AtomicU32::new(0);
static BOARD_DIR_HIGH: AtomicU32 = AtomicU32::new(0);
static BOARD_LAST_STEP_TICK: AtomicU32 = AtomicU32::new(0);

struct IsrCell<T>(core::cell::UnsafeCell<Option<T>>);
// SAFETY: single core; filled and emptied with the tick disabled.
unsafe impl<T> Sync for IsrCell<T> {}

struct BoardStepPin(bool);
impl PinErrorType for BoardStepPin {
    type Error = Infallible;
}
impl OutputPin for BoardStepPin {
    fn set_low(&mut self) -> Result<(), Infallible> {
        self.0 = false;
        Ok(())
    }
    fn set_high(&mut self) -> Result<(), Infallible> {
        if !self.0 {
            let d = if BOARD_DIR_HIGH.load(Ordering::Relaxed) != 0 {
                1
            } else {
                u32::MAX
            };
            BOARD_USTEPS.fetch_add(d, Ordering::Relaxed);
        }
        self.0 = true;
        Ok(())
    }
}

struct BoardDirPin;
impl PinErrorType for BoardDirPin {
    type Error = Infallible;
}
impl OutputPin for BoardDirPin {
    fn set_low(&mut self) -> Result<(), Infallible> {
        BOARD_DIR_HIGH.store(0, Ordering::Relaxed);
        Ok(())
    }
    fn set_high(&mut self) -> Result<(), Infallible> {
        BOARD_DIR_HIGH.store(1, Ordering::Relaxed);
        Ok(())
    }
}

struct BoardSpi;
impl SpiErrorType for BoardSpi {
    type Error = Infallible;
}
impl SpiDevice for BoardSpi {
    fn transaction(&mut self, ops: &mut [Operation<'_, u8>]) -> Result<(), Infallible> {
        let usteps = BOARD_USTEPS.load(Ordering::Relaxed) as i32 as i64;
        let counts = CFG.motor.usteps_to_counts(usteps) as i16;
        let frame = encode_frame(joint_counts_to_raw(counts, &CFG.encoder), false);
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

type BoardCtrl<'a> =
    JointController<BoardSpi, SharedStep, BoardDirPin, Pin<'a>, Bridge<'a>, Adc<'a>>;

/// Thread mode's side: one ms of work once the ISR has ticked 100 times.
fn board_ms(ctrl: &mut BoardCtrl<'_>, plant: &RefCell<Plant>, now_ms: &mut u64, ticks: &mut u32) {
    *ticks += 100;
    while TICKS.load(Ordering::Relaxed) < *ticks {
        core::hint::spin_loop();
    }
    plant.borrow_mut().advance_ms();
    *now_ms += 1;
    let now = Ticks::from_ms(*now_ms);
    let latch = GeneralCall::Latch {
        sample_seq: *now_ms as u8,
    }
    .encode();
    board_write(ctrl, true, &latch, now);
    ctrl.poll(now);
}

fn board_write(ctrl: &mut BoardCtrl<'_>, gc: bool, bytes: &[u8], now: Ticks) {
    ctrl.i2c_address_matched(gc, false);
    for b in bytes {
        ctrl.i2c_byte_written(*b);
    }
    ctrl.i2c_stop(now);
}

fn board_command(ctrl: &mut BoardCtrl<'_>, cmd: JointCommand, now: Ticks) -> bool {
    let addr = ctrl.i2c_address();
    board_write(ctrl, false, &cmd.encode(addr), now);
    ctrl.i2c_address_matched(false, true);
    let mut buf = [0u8; 16];
    let n = cmd.reply_len().min(buf.len());
    for b in buf.iter_mut().take(n) {
        *b = ctrl.i2c_byte_requested();
    }
    ctrl.i2c_stop(now);
    accepted(JointReply::decode(cmd.reply_kind(), addr, &buf[..n]).ok())
}

fn board_move_session() -> TestResult {
    let plant = RefCell::new(Plant::default());
    let hw = JointHardware {
        encoder: BoardSpi,
        step: SharedStep::new(&BOARD_CHANNEL),
        dir: BoardDirPin,
        enable: Pin(&plant, 2),
        clutch: Bridge(&plant, 0),
        brake: Bridge(&plant, 1),
        current: Adc(&plant),
    };
    let mut ctrl: BoardCtrl<'_> = JointController::new(CFG, hw, Ticks::ZERO);
    let (mut now_ms, mut ticks) = (0u64, TICKS.load(Ordering::Relaxed));
    let mut ms = |ctrl: &mut BoardCtrl<'_>| board_ms(ctrl, &plant, &mut now_ms, &mut ticks);
    ms(&mut ctrl);
    let now = Ticks::from_ms(1);
    check!(
        board_command(
            &mut ctrl,
            JointCommand::SetMode {
                mode: JointMode::Active
            },
            now
        ),
        "board: set mode"
    );
    for _ in 0..3000 {
        if ctrl.joint_state() == JointState::Active {
            break;
        }
        ms(&mut ctrl);
    }
    check!(
        ctrl.joint_state() == JointState::Active,
        "board: not active"
    );
    let now = Ticks::from_ms(5000);
    let prepare = JointCommand::PrepareMove {
        target_counts: 1820,
        duration_ms: 1000,
        move_id: 1,
    };
    check!(board_command(&mut ctrl, prepare, now), "board: prepare");
    // The ISR picks the profile up on its next tick: that is its tick 1.
    let start_tick = TICKS.load(Ordering::Relaxed);
    board_write(
        &mut ctrl,
        true,
        &GeneralCall::Start { move_id: 1 }.encode(),
        now,
    );
    let start_tick = start_tick.max(TICKS.load(Ordering::Relaxed).saturating_sub(1));
    for _ in 0..1500 {
        ms(&mut ctrl);
        if ctrl.joint_state() == JointState::Active {
            break;
        }
    }
    check!(
        ctrl.joint_state() == JointState::Active,
        "board: move never ended"
    );
    check!(
        ctrl.fault() == navi_protocol::i2c::FaultCode::None,
        "board: faulted"
    );
    let usteps = BOARD_USTEPS.load(Ordering::Relaxed) as i32;
    let expected = CFG.motor.counts_to_usteps(1820) as i32;
    check!(usteps == expected, "board: wrong step count");
    check!(
        ctrl.status().step_position == expected,
        "board: step position"
    );
    let arrival = BOARD_LAST_STEP_TICK
        .load(Ordering::Relaxed)
        .wrapping_sub(start_tick);
    check!(arrival.abs_diff(100_000) <= 1, "board: last step not at T");
    let t = ctrl.step_timing();
    check!(
        t.late_faults == 0 && t.late_ticks == 0,
        "board: late step ticks"
    );
    Ok(())
}

/// The controller with a `SharedStep`, its `StepIsr` in the step
/// interrupt pre-empting poll and the I2C events at will (no lock: thread
/// mode is the only core user): the move arrives to the step, on time.
fn controller_moves_with_a_preempting_step_isr() -> TestResult {
    // SAFETY: set-up with SysTick idle; the handler is the only other user.
    let mut p = unsafe { cortex_m::Peripherals::steal() };
    unsafe {
        *BOARD_ISR.0.get() = Some(StepIsr::new(
            BoardStepPin(false),
            StepClock::for_time_base(96_000_000),
            0,
        ));
        p.SCB.set_priority(SystemHandler::SysTick, 0);
    }
    BOARD_USTEPS.store(0, Ordering::Relaxed);
    p.SYST.set_clock_source(SystClkSource::Core);
    p.SYST.set_reload(TICK_PERIOD_COUNTS - 1);
    p.SYST.clear_current();
    p.SYST.enable_interrupt();
    p.SYST.enable_counter();
    let r = board_move_session();
    p.SYST.disable_interrupt();
    p.SYST.set_reload(0x00FF_FFFF);
    p.SYST.clear_current();
    // SAFETY: the tick is off.
    unsafe { *BOARD_ISR.0.get() = None };
    r
}

#[entry]
fn main() -> ! {
    let tests: [Test; 10] = [
        ("ramp_arrives_at_t", ramp_arrives_at_t),
        ("ramp_pseudo_random_profiles", ramp_pseudo_random_profiles),
        ("ramp_infeasible_reports_min", ramp_infeasible_reports_min),
        ("brake_lock_on_threshold", brake_lock_on_threshold),
        ("brake_faults", brake_faults),
        ("brake_calibration", brake_calibration),
        ("codec_round_trip_and_rejects", codec_round_trip_and_rejects),
        ("encoder_frame_parity", encoder_frame_parity),
        ("controller_move_end_to_end", controller_move_end_to_end),
        (
            "controller_bad_pec_never_moves",
            controller_bad_pec_never_moves,
        ),
    ];
    let (mut passed, mut failed) = (0u32, 0u32);
    for (name, test) in tests {
        match test() {
            Ok(()) => {
                passed += 1;
                hprintln!("test {} ... ok", name);
            }
            Err(msg) => {
                failed += 1;
                hprintln!("test {} ... FAILED: {}", name, msg);
            }
        }
    }
    // Harness self-check: an image built with NAVI_QEMU_FORCE_FAIL set must
    // make `cargo xtask qemu-test` fail.
    if option_env!("NAVI_QEMU_FORCE_FAIL").is_some() {
        failed += 1;
        hprintln!("test forced_failure ... FAILED: NAVI_QEMU_FORCE_FAIL is set");
    }
    let syst = match cortex_m::Peripherals::take() {
        Some(p) => p.SYST,
        None => {
            hprintln!("cannot take peripherals");
            debug::exit(debug::EXIT_FAILURE);
            halt()
        }
    };
    let mut clock = Clock::new(syst);
    let benches: [Bench; 4] = [
        ("controller_moves_with_a_preempting_step_isr", |_| {
            controller_moves_with_a_preempting_step_isr()
        }),
        ("bench", bench),
        ("bench_step_isr", step_isr_bench),
        ("bench_masked_windows", masked_bench),
    ];
    for (name, run) in benches {
        match run(&mut clock) {
            Ok(()) => {
                passed += 1;
                hprintln!("test {} ... ok", name);
            }
            Err(msg) => {
                failed += 1;
                hprintln!("test {} ... FAILED: {}", name, msg);
            }
        }
    }
    hprintln!("{} passed, {} failed", passed, failed);
    debug::exit(if failed == 0 {
        debug::EXIT_SUCCESS
    } else {
        debug::EXIT_FAILURE
    });
    halt()
}

#[panic_handler]
fn panic(info: &core::panic::PanicInfo) -> ! {
    hprintln!("panic: {}", info);
    hprintln!("0 passed, 1 failed");
    debug::exit(debug::EXIT_FAILURE);
    halt()
}

/// After a semihosting exit (never returns under QEMU): sleep forever.
fn halt() -> ! {
    loop {
        cortex_m::asm::wfi();
    }
}
