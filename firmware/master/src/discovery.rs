//! Start-up discovery: IDENTIFY every configured address and judge the
//! answers (missing joints, two addresses claiming one joint index, joints
//! at the wrong position, protocol-version mismatches).

use core::fmt;

use embedded_hal::i2c::I2c;
use navi_protocol::i2c::{IdentifyReply, JointCommand, JointReply};
use navi_protocol::{link, MAX_JOINTS, PROTOCOL_VERSION};

use crate::bus::{self, BusFault, BusStats};

/// What discovery learnt about one configured joint position.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[non_exhaustive]
pub enum JointPresence {
    /// Not probed yet.
    NotProbed,
    /// Answered with the right version and index.
    Found(IdentifyReply),
    /// Did not answer IDENTIFY after every retry.
    Missing {
        /// Last fault seen.
        fault: BusFault,
    },
    /// Speaks another protocol version; the master will not drive it.
    VersionMismatch {
        /// The joint's version.
        theirs: u8,
        /// The master's version.
        ours: u8,
    },
    /// Reports a joint index another address also reports.
    Duplicate {
        /// The index both report.
        index: u8,
        /// The other configured position reporting it.
        other: u8,
    },
    /// Reports another joint index than its configured position.
    WrongIndex {
        /// The index the joint reports.
        reported: u8,
    },
}

impl JointPresence {
    /// Whether the master may drive this joint.
    pub fn usable(&self) -> bool {
        matches!(self, Self::Found(_))
    }

    /// The link form (answer to `GetDiscovery`): the same verdicts, the bus
    /// fault reduced to a [`link::ProbeFault`].
    pub fn to_link(&self) -> link::JointPresence {
        match *self {
            Self::NotProbed => link::JointPresence::NotProbed,
            Self::Found(id) => link::JointPresence::Found(id),
            Self::Missing { fault } => link::JointPresence::Missing {
                fault: match fault {
                    BusFault::Nak => link::ProbeFault::NoAcknowledge,
                    BusFault::Hal(_) => link::ProbeFault::BusError,
                    BusFault::Frame(e) => link::ProbeFault::BadReply {
                        frame_error: e.code(),
                    },
                    BusFault::WrongReply { got, .. } => link::ProbeFault::WrongReply { got },
                    BusFault::CorruptedWrite { frame_error } => {
                        link::ProbeFault::BadReply { frame_error }
                    }
                },
            },
            Self::VersionMismatch { theirs, ours } => {
                link::JointPresence::VersionMismatch { theirs, ours }
            }
            Self::Duplicate { index, other } => link::JointPresence::Duplicate { index, other },
            Self::WrongIndex { reported } => link::JointPresence::WrongIndex { reported },
        }
    }
}

impl fmt::Display for JointPresence {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NotProbed => write!(f, "not probed yet"),
            Self::Found(id) => write!(
                f,
                "found: joint {} firmware {}.{}",
                id.joint_index, id.firmware_version[0], id.firmware_version[1]
            ),
            Self::Missing { fault } => write!(f, "missing ({fault}); check wiring and address"),
            Self::VersionMismatch { theirs, ours } => write!(
                f,
                "protocol v{theirs}, master speaks v{ours}; reflash the joint"
            ),
            Self::Duplicate { index, other } => write!(
                f,
                "reports joint index {index} like position {other}; reconfigure one address"
            ),
            Self::WrongIndex { reported } => {
                write!(f, "reports joint index {reported}; fix the address map")
            }
        }
    }
}

/// The outcome of discovery, one entry per configured joint position.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Discovery {
    /// Per configured position (entries past the joint count stay `NotProbed`).
    pub joints: [JointPresence; MAX_JOINTS],
    /// Configured joints.
    pub joint_count: u8,
}

impl Discovery {
    /// Nothing probed yet.
    pub const fn new(joint_count: u8) -> Self {
        Self {
            joints: [JointPresence::NotProbed; MAX_JOINTS],
            joint_count,
        }
    }

    /// Entries of the configured joints.
    pub fn configured(&self) -> &[JointPresence] {
        let n = usize::from(self.joint_count).min(MAX_JOINTS);
        self.joints.get(..n).unwrap_or(&[])
    }

    /// Joints the master may drive.
    pub fn usable_count(&self) -> u8 {
        self.configured().iter().filter(|p| p.usable()).count() as u8
    }

    /// The first configured joint that is not usable, with its presence.
    pub fn first_problem(&self) -> Option<(u8, JointPresence)> {
        self.configured()
            .iter()
            .enumerate()
            .find(|(_, p)| !p.usable())
            .map(|(i, p)| (i as u8, *p))
    }

    /// Every configured joint answered correctly.
    pub fn complete(&self) -> bool {
        self.first_problem().is_none()
    }
}

/// Probes every address in `addrs` (joint position = slice index).
pub fn discover<I: I2c>(i2c: &mut I, addrs: &[u8], retries: u8, stats: &mut BusStats) -> Discovery {
    let count = addrs.len().min(MAX_JOINTS);
    let mut result = Discovery::new(count as u8);
    for (pos, &addr) in addrs.iter().take(count).enumerate() {
        let presence = match bus::command(i2c, addr, JointCommand::Identify, retries, stats) {
            Err(failure) => JointPresence::Missing {
                fault: failure.last,
            },
            Ok(JointReply::Identify(id)) if id.protocol_version != PROTOCOL_VERSION => {
                JointPresence::VersionMismatch {
                    theirs: id.protocol_version,
                    ours: PROTOCOL_VERSION,
                }
            }
            Ok(JointReply::Identify(id)) => JointPresence::Found(id),
            // `bus::command` decodes the kind IDENTIFY selects, so this arm
            // is unreachable; treat it as a joint that did not answer.
            Ok(_) => JointPresence::Missing {
                fault: BusFault::Nak,
            },
        };
        if let Some(slot) = result.joints.get_mut(pos) {
            *slot = presence;
        }
    }
    // Judge indices only after every answer is in: a duplicate names both
    // positions, whichever answered first.
    let snapshot = result.joints;
    for (pos, presence) in snapshot.iter().enumerate().take(count) {
        let JointPresence::Found(id) = presence else {
            continue;
        };
        let other = snapshot.iter().enumerate().take(count).find(|(p, other)| {
            *p != pos && matches!(other, JointPresence::Found(o) if o.joint_index == id.joint_index)
        });
        let verdict = match other {
            Some((other_pos, _)) => JointPresence::Duplicate {
                index: id.joint_index,
                other: other_pos as u8,
            },
            None if usize::from(id.joint_index) != pos => JointPresence::WrongIndex {
                reported: id.joint_index,
            },
            None => continue,
        };
        if let Some(slot) = result.joints.get_mut(pos) {
            *slot = verdict;
        }
    }
    result
}
