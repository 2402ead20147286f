//! The emulated arm in process and in emulated time, for trials that run a
//! workflow many times (the CT trial of issue 11; the fluoroscopy trial
//! has its own copy of [`InProcessArm`] in `cli/fluoro_stereo.rs`, which
//! can switch to this one). The arm is the real firmware cores of
//! `navi_hil`; the host drives it through the same [`Arm`] session `navi
//! move` uses, over a private link whose `recv` runs the emulator while
//! the client waits, so a 3 s move costs the emulator's compute, not 3 s
//! of wall time, and a run is deterministic for its seed.

use std::collections::VecDeque;
use std::time::Duration;

use anyhow::{bail, Context as _};
use navi_hil::arm::{EmulatedArm, SimHand};
use navi_protocol::i2c::JointMode;

use crate::arm::{Arm, ConfigWrite};
use crate::arm_config::ArmConfig;
use crate::kinematics::targeting::{self, NeedlePlan};
use crate::kinematics::{JointLimits, JointVector, JOINTS};

/// Emulated time per emulator step while the client waits.
const EMULATOR_STEP: Duration = Duration::from_micros(250);

/// An in-process link to the emulated arm in emulated time.
pub struct InProcessArm {
    arm: EmulatedArm,
    rx: VecDeque<u8>,
    scratch: Vec<u8>,
}

impl InProcessArm {
    /// Wraps a powered-up emulated arm.
    pub fn new(arm: EmulatedArm) -> Self {
        Self {
            arm,
            rx: VecDeque::new(),
            scratch: Vec::new(),
        }
    }

    /// The emulated arm (read its true shaft angles, its clock).
    pub fn emulated(&self) -> &EmulatedArm {
        &self.arm
    }
}

impl crate::link::Transport for InProcessArm {
    fn send(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.arm.host_write(bytes);
        Ok(())
    }
    fn recv(&mut self, buf: &mut [u8], timeout: Duration) -> std::io::Result<usize> {
        let end = self.arm.now_ns() + timeout.as_nanos() as u64;
        loop {
            if !self.rx.is_empty() {
                let n = buf.len().min(self.rx.len());
                for (slot, b) in buf.iter_mut().zip(self.rx.drain(..n)) {
                    *slot = b;
                }
                return Ok(n);
            }
            let now = self.arm.now_ns();
            if now >= end {
                return Ok(0);
            }
            let step = (EMULATOR_STEP.as_nanos() as u64).min(end - now);
            self.arm
                .run_for(Duration::from_nanos(step))
                .map_err(|e| std::io::Error::other(e.to_string()))?;
            self.scratch.clear();
            self.arm.host_read(&mut self.scratch);
            self.rx.extend(self.scratch.iter().copied());
        }
    }
    fn now(&self) -> Duration {
        Duration::from_nanos(self.arm.now_ns())
    }
}

/// A session on an in-process emulated arm, with its simulated hand.
pub struct EmulatedRun {
    /// The arm session (configuration written and read back at start).
    pub arm: Arm<InProcessArm>,
    /// The simulated hand of the same arm (strategy I's touching).
    pub hand: SimHand,
}

impl EmulatedRun {
    /// Builds a 6-joint emulated arm seeded with `seed`, powers it up and
    /// connects a session with `config` written to the joints.
    pub fn start(seed: u64, config: &ArmConfig) -> anyhow::Result<Self> {
        let mut emulated = EmulatedArm::new(navi_hil::arm::ArmConfig {
            joints: JOINTS,
            seed,
            clock: navi_hil::arm::Clock::AsFastAsPossible,
            ..navi_hil::arm::ArmConfig::default()
        })
        .context("building the emulated arm")?;
        crate::arm::emulated::settle_discovery(&mut emulated)?;
        let hand = emulated.sim_hand();
        let client = crate::link::ArmClient::connect(
            InProcessArm::new(emulated),
            crate::link::ClientOptions::default(),
        )
        .context("connecting to the emulated arm")?;
        let arm = Arm::start(client, config, ConfigWrite::Write)?;
        Ok(Self { arm, hand })
    }

    /// Emulated time since the arm powered up.
    pub fn now(&self) -> Duration {
        self.arm.client.now()
    }

    /// Joint angles from the encoders, rad.
    pub fn encoders(&mut self) -> anyhow::Result<JointVector> {
        let s = self.arm.status()?;
        let mut q = [f64::NAN; JOINTS];
        for (slot, j) in q.iter_mut().zip(&s.joints) {
            *slot = j.angle_rad.unwrap_or(f64::NAN);
        }
        if q.iter().any(|v| !v.is_finite()) {
            bail!("a joint of the emulated arm does not report its angle");
        }
        Ok(JointVector(q))
    }

    /// Executes `plan` from `from` (the encoders) in one synchronised move
    /// ([`targeting::joint_move`]), leaves the arm locked, returns the
    /// measured angles.
    pub fn move_to(
        &mut self,
        from: &JointVector,
        plan: &NeedlePlan,
        limits: &JointLimits,
    ) -> anyhow::Result<JointVector> {
        let mv = targeting::joint_move(from, plan, limits)?;
        let report = self
            .arm
            .execute(&mv.q_rad.0, Some(mv.time_s()), JointMode::Locked)?;
        let mut q = [f64::NAN; JOINTS];
        for a in &report.joints {
            if let Some(slot) = usize::from(a.joint)
                .checked_sub(1)
                .and_then(|i| q.get_mut(i))
            {
                *slot = a.measured_rad;
            }
        }
        if q.iter().any(|v| !v.is_finite()) {
            bail!("the move ran but not every joint reported its angle");
        }
        Ok(JointVector(q))
    }
}
