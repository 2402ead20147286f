//! A minimal in-process host for deterministic scenario tests: encodes
//! requests with the protocol crate, decodes everything the master sends,
//! keeps heartbeats going, all in emulated time (no pty, no wall clock).

use std::time::Duration;

use navi_protocol::link::{
    decode_frame, encode_frame, ArmSample, FeedEvent, FrameAccumulator, Header, HostToMaster,
    JointReport, MasterToHost, MAX_LINK_FRAME,
};
use navi_protocol::PROTOCOL_VERSION;

use super::engine::{ArmEngine, ArmError, JointCore, JointNode, MasterCore};
use crate::i2c::EmulatedBus;

/// Heartbeat period of [`LinkHost::run_ms`] (a quarter of the master's
/// default 200 ms watchdog).
pub const HEARTBEAT_PERIOD_MS: u64 = 50;
/// Granularity of [`LinkHost::run_ms`] and [`LinkHost::wait_for`].
pub const HOST_STEP_MS: u64 = 10;

/// The host side of the in-process link.
#[derive(Debug, Default)]
pub struct LinkHost {
    seq: u16,
    acc: FrameAccumulator<MAX_LINK_FRAME>,
    since_heartbeat_ms: u64,
    /// Every non-telemetry message received, oldest first.
    pub inbox: Vec<MasterToHost>,
    /// Telemetry samples received.
    pub telemetry: u64,
    /// The latest telemetry sample.
    pub last_telemetry: Option<ArmSample>,
    /// Frames that did not decode.
    pub bad_frames: u64,
}

impl LinkHost {
    /// A host that has sent nothing yet.
    pub fn new() -> Self {
        Self::default()
    }

    /// Sends `msg` with the next seq; returns that seq.
    pub fn send<J, M>(
        &mut self,
        arm: &mut ArmEngine<J, M>,
        msg: &HostToMaster,
    ) -> Result<u16, ArmError>
    where
        J: JointCore,
        M: MasterCore<EmulatedBus<JointNode<J>>>,
    {
        self.seq = self.seq.wrapping_add(1);
        let mut buf = [0u8; MAX_LINK_FRAME];
        let n = encode_frame(&Header::new(self.seq), msg, &mut buf).map_err(ArmError::Link)?;
        arm.host_write(buf.get(..n).unwrap_or(&[]));
        Ok(self.seq)
    }

    /// Decodes what the master sent so far into `inbox` / telemetry.
    pub fn pump<J, M>(&mut self, arm: &mut ArmEngine<J, M>)
    where
        J: JointCore,
        M: MasterCore<EmulatedBus<JointNode<J>>>,
    {
        let mut bytes = Vec::new();
        arm.host_read(&mut bytes);
        for b in bytes {
            if let FeedEvent::Frame(f) = self.acc.push(b) {
                match decode_frame::<MasterToHost>(f) {
                    Ok((_, MasterToHost::Telemetry(s))) => {
                        self.telemetry += 1;
                        self.last_telemetry = Some(s);
                    }
                    Ok((_, m)) => self.inbox.push(m),
                    Err(_) => self.bad_frames += 1,
                }
            }
        }
    }

    /// Runs `ms` of emulated time in [`HOST_STEP_MS`] steps, sending a
    /// heartbeat every [`HEARTBEAT_PERIOD_MS`] and decoding replies.
    pub fn run_ms<J, M>(&mut self, arm: &mut ArmEngine<J, M>, ms: u64) -> Result<(), ArmError>
    where
        J: JointCore,
        M: MasterCore<EmulatedBus<JointNode<J>>>,
    {
        for _ in 0..ms.div_ceil(HOST_STEP_MS) {
            if self.since_heartbeat_ms == 0 {
                self.send(arm, &HostToMaster::Heartbeat)?;
            }
            self.since_heartbeat_ms =
                (self.since_heartbeat_ms + HOST_STEP_MS) % HEARTBEAT_PERIOD_MS;
            arm.run_for(Duration::from_millis(HOST_STEP_MS))?;
            self.pump(arm);
        }
        Ok(())
    }

    /// Runs (with heartbeats) until a message matching `pred` arrives, which
    /// is removed from the inbox and returned; `None` after `timeout_ms`.
    pub fn wait_for<J, M>(
        &mut self,
        arm: &mut ArmEngine<J, M>,
        timeout_ms: u64,
        mut pred: impl FnMut(&MasterToHost) -> bool,
    ) -> Result<Option<MasterToHost>, ArmError>
    where
        J: JointCore,
        M: MasterCore<EmulatedBus<JointNode<J>>>,
    {
        for _ in 0..=timeout_ms / HOST_STEP_MS {
            if let Some(i) = self.inbox.iter().position(&mut pred) {
                return Ok(Some(self.inbox.remove(i)));
            }
            self.run_ms(arm, HOST_STEP_MS)?;
        }
        Ok(None)
    }

    /// Hello with our protocol version; returns the joint count the master
    /// reports (None: no reply within 500 ms). Lets the master finish its
    /// start-up discovery first (its first ~2 ms: a Hello before that is
    /// answered with the joints found so far).
    pub fn handshake<J, M>(&mut self, arm: &mut ArmEngine<J, M>) -> Result<Option<u8>, ArmError>
    where
        J: JointCore,
        M: MasterCore<EmulatedBus<JointNode<J>>>,
    {
        const DISCOVERY_NS: u64 = 20_000_000;
        if arm.now_ns() < DISCOVERY_NS {
            arm.run_for(Duration::from_nanos(DISCOVERY_NS - arm.now_ns()))?;
        }
        let seq = self.send(
            arm,
            &HostToMaster::Hello {
                protocol_version: PROTOCOL_VERSION,
                host_build: 0,
            },
        )?;
        let reply = self.wait_for(
            arm,
            500,
            |m| matches!(m, MasterToHost::HelloReply { reply_to, .. } if *reply_to == seq),
        )?;
        Ok(match reply {
            Some(MasterToHost::HelloReply { joint_count, .. }) => Some(joint_count),
            _ => None,
        })
    }

    /// GetStatus; the joints' reports (None: no Status within 500 ms).
    pub fn status<J, M>(
        &mut self,
        arm: &mut ArmEngine<J, M>,
    ) -> Result<Option<Vec<JointReport>>, ArmError>
    where
        J: JointCore,
        M: MasterCore<EmulatedBus<JointNode<J>>>,
    {
        let seq = self.send(arm, &HostToMaster::GetStatus)?;
        let reply = self.wait_for(
            arm,
            500,
            |m| matches!(m, MasterToHost::Status { reply_to, .. } if *reply_to == seq),
        )?;
        Ok(match reply {
            Some(MasterToHost::Status { joints, .. }) => Some(joints.into_iter().collect()),
            _ => None,
        })
    }
}
