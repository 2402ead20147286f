//! The host side of a UR controller, real or emulated: RTDE for state and
//! URScript for motion, with the safety rule of this project: a protective
//! or emergency stop (or any robot mode but running) stops everything on
//! the host side and is reported in words.

use crate::primary::{PrimaryMessage, ScriptClient};
use crate::rtde::client::{ClientError, RtdeClient};
use crate::rtde::{RobotState, RuntimeState};
use crate::urscript::Command;
use std::net::{SocketAddr, ToSocketAddrs};
use std::time::{Duration, Instant};

/// Why a host-side operation stopped.
#[derive(Debug)]
#[non_exhaustive]
pub enum Ur5Error {
    Rtde(ClientError),
    /// The script port could not be reached or written.
    Script(std::io::Error),
    /// The controller refused or aborted a program (its text).
    Program(String),
    /// A safety event (protective stop, emergency stop) or a robot mode
    /// that does not allow motion, in words.
    Safety(String),
    /// The program did not finish within the bound.
    Timeout {
        waited: Duration,
    },
    /// The host name did not resolve.
    Resolve(String),
}

impl core::fmt::Display for Ur5Error {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Ur5Error::Rtde(e) => write!(f, "{e}"),
            Ur5Error::Script(e) => write!(
                f,
                "URScript port: {e} (is the controller reachable on TCP 30002?)"
            ),
            Ur5Error::Program(t) => write!(f, "the controller refused the program: {t}"),
            Ur5Error::Safety(t) => {
                write!(f, "stopped: {t}; clear it on the controller, then retry")
            }
            Ur5Error::Timeout { waited } => write!(
                f,
                "the motion did not finish within {:.1} s",
                waited.as_secs_f64()
            ),
            Ur5Error::Resolve(h) => write!(f, "cannot resolve host {h}"),
        }
    }
}

impl std::error::Error for Ur5Error {}

impl From<ClientError> for Ur5Error {
    fn from(e: ClientError) -> Self {
        Ur5Error::Rtde(e)
    }
}

/// Resolves `host:port`.
pub fn resolve(host: &str, port: u16) -> Result<SocketAddr, Ur5Error> {
    (host, port)
        .to_socket_addrs()
        .ok()
        .and_then(|mut a| a.next())
        .ok_or_else(|| Ur5Error::Resolve(host.into()))
}

/// State timeout: 10 controller periods at 125 Hz.
pub const STATE_TIMEOUT: Duration = Duration::from_millis(80);

/// RTDE + URScript connections to one controller.
pub struct Ur5Client {
    pub rtde: RtdeClient,
    pub script: ScriptClient,
}

impl Ur5Client {
    pub fn connect(
        rtde: SocketAddr,
        script: SocketAddr,
        timeout: Duration,
    ) -> Result<Self, Ur5Error> {
        let rtde = RtdeClient::connect(rtde, timeout)?;
        let script = ScriptClient::connect(script, timeout).map_err(Ur5Error::Script)?;
        Ok(Ur5Client { rtde, script })
    }

    /// The newest state.
    pub fn state(&mut self) -> Result<RobotState, Ur5Error> {
        Ok(self
            .rtde
            .latest_state(STATE_TIMEOUT.max(Duration::from_millis(500)))?)
    }

    /// Refusals the controller reported since the last call.
    pub fn program_errors(&self) -> Vec<String> {
        self.script
            .poll_messages()
            .into_iter()
            .filter_map(|m| match m {
                Ok(PrimaryMessage::RuntimeException { text, .. }) => Some(text),
                Ok(_) => None,
                Err(e) => Some(e),
            })
            .collect()
    }

    /// Sends a program and waits until it ran and the robot is still,
    /// failing on a refusal, a safety event or `timeout`.
    pub fn run_and_wait(
        &mut self,
        program: &[Command],
        timeout: Duration,
    ) -> Result<RobotState, Ur5Error> {
        let _ = self.program_errors();
        self.script.send(program).map_err(Ur5Error::Script)?;
        let start = Instant::now();
        let mut seen_playing = false;
        loop {
            let s = self
                .rtde
                .recv_state(STATE_TIMEOUT.max(Duration::from_millis(500)))?;
            if let Some(e) = self.program_errors().into_iter().next() {
                return Err(Ur5Error::Program(e));
            }
            if let Some(why) = s.safety_event() {
                return Err(Ur5Error::Safety(why));
            }
            seen_playing |= s.runtime_state == RuntimeState::Playing;
            let still = s.actual_qd_rad_s.iter().all(|v| v.abs() < 1e-6);
            let waited = start.elapsed();
            if s.runtime_state == RuntimeState::Stopped
                && still
                && (seen_playing || waited > Duration::from_millis(300))
            {
                return Ok(s);
            }
            if waited > timeout {
                self.stop(2.0);
                return Err(Ur5Error::Timeout { waited });
            }
        }
    }

    /// Best effort `stopj(a)` (rad/s^2).
    pub fn stop(&mut self, a: f64) {
        let _ = self.script.send(&[Command::Stopj { a }]);
    }
}
