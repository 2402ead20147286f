//! Fault specs as text, for `navi sim --fault SPEC` and tests: one fault per
//! spec, applied to an [`ArmConfig`]. Syntax in [`FAULT_SPEC_HELP`].

use std::fmt;

use navi_protocol::i2c::JOINT_BASE_ADDR;

use super::engine::ArmConfig;
use crate::i2c::SilentTarget;
use crate::physics::{JointFaults, JointParams, BRAKE, CLUTCH};

/// The accepted specs (JOINT = joint index from 0; TIME = emulated time,
/// `2.5`, `2.5s` or `2500ms`, default 0; RATE = probability in [0, 1]).
pub const FAULT_SPEC_HELP: &str = "\
bus-bit-error=RATE        flip each bus bit with probability RATE
bus-nak=RATE              NAK each acknowledged bus byte with probability RATE
silent=JOINT[@TIME]       joint stops answering on the bus
stall=JOINT[@TIME]        joint's motor jams (every step missed)
overload=JOINT:NM[@TIME]  extra load torque in N*m (missed steps beyond the stepper's torque)
weak-brake=JOINT[:MA]     brake current plateaus at MA (default 300): never reaches its threshold
weak-clutch=JOINT[:MA]    the same for the clutch
encoder-error=JOINT[@TIME] encoder reports its error flag
encoder-glitch=JOINT:RATE a random encoder reading with probability RATE per read
reversed-motor=JOINT      motor wired reversed: it turns against DIR, the encoder moves the wrong way
estop-button=TIME         the master board's E-stop button is pressed at TIME and stays pressed
link-garbage=RATE         insert a random byte before each link byte with probability RATE (both ways)
link-drop=RATE            drop each link byte with probability RATE (both ways)
link-disappear=TIME       the pty closes at TIME";

/// Why a spec was refused.
#[derive(Debug, Clone, PartialEq, Eq)]
#[non_exhaustive]
pub enum FaultSpecError {
    /// Not one of [`FAULT_SPEC_HELP`]'s names.
    UnknownFault(String),
    /// A value that does not parse or is out of range.
    BadValue {
        /// The fault name.
        fault: String,
        /// The offending text.
        value: String,
    },
    /// Joint index beyond the arm.
    BadJoint {
        /// Requested index.
        joint: usize,
        /// Joints in the arm.
        joints: usize,
    },
}

impl fmt::Display for FaultSpecError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::UnknownFault(name) => {
                write!(
                    f,
                    "unknown fault `{name}`; known faults:\n{FAULT_SPEC_HELP}"
                )
            }
            Self::BadValue { fault, value } => {
                write!(
                    f,
                    "bad value `{value}` for fault `{fault}`; syntax:\n{FAULT_SPEC_HELP}"
                )
            }
            Self::BadJoint { joint, joints } => {
                write!(
                    f,
                    "joint {joint} does not exist: the arm has joints 0..{joints}"
                )
            }
        }
    }
}

impl std::error::Error for FaultSpecError {}

fn parse_time_ns(s: &str) -> Option<u64> {
    let (num, scale) = if let Some(v) = s.strip_suffix("ms") {
        (v, 1e6)
    } else if let Some(v) = s.strip_suffix('s') {
        (v, 1e9)
    } else {
        (s, 1e9)
    };
    let v: f64 = num.trim().parse().ok()?;
    (v.is_finite() && v >= 0.0).then(|| (v * scale).round() as u64)
}

fn parse_rate(s: &str) -> Option<f64> {
    let v: f64 = s.trim().parse().ok()?;
    (0.0..=1.0).contains(&v).then_some(v)
}

impl ArmConfig {
    /// Applies one fault spec (see [`FAULT_SPEC_HELP`]).
    pub fn apply_fault_spec(&mut self, spec: &str) -> Result<(), FaultSpecError> {
        let (name, value) = spec.split_once('=').unwrap_or((spec, ""));
        let name = name.trim();
        let bad = || FaultSpecError::BadValue {
            fault: name.to_string(),
            value: value.to_string(),
        };
        // JOINT[:ARG][@TIME]
        let (head, at_ns) = match value.split_once('@') {
            Some((h, t)) => (h, parse_time_ns(t).ok_or_else(bad)?),
            None => (value, 0),
        };
        let (joint_txt, arg) = match head.split_once(':') {
            Some((j, a)) => (j, Some(a)),
            None => (head, None),
        };
        let joints = self.joints;
        let joint = || -> Result<usize, FaultSpecError> {
            let j: usize = joint_txt.trim().parse().map_err(|_| bad())?;
            if j >= joints {
                return Err(FaultSpecError::BadJoint { joint: j, joints });
            }
            Ok(j)
        };
        match name {
            "bus-bit-error" => {
                self.faults.bus.bit_error_rate = parse_rate(value).ok_or_else(bad)?
            }
            "bus-nak" => self.faults.bus.nak_rate = parse_rate(value).ok_or_else(bad)?,
            "silent" => {
                let j = joint()?;
                self.faults.bus.silent.push(SilentTarget {
                    address: JOINT_BASE_ADDR + j as u8,
                    from_ns: at_ns,
                });
            }
            "stall" => {
                let j = joint()?;
                self.joint_faults(j).stall_from_ns = Some(at_ns);
            }
            "overload" => {
                let j = joint()?;
                let nm: f64 = arg.and_then(|a| a.trim().parse().ok()).ok_or_else(bad)?;
                if !nm.is_finite() {
                    return Err(bad());
                }
                self.joint_faults(j).overload_from_ns = Some((at_ns, nm));
            }
            "weak-brake" | "weak-clutch" => {
                let j = joint()?;
                let ma: u16 = match arg {
                    Some(a) => a.trim().parse().map_err(|_| bad())?,
                    None => 300,
                };
                let unit = if name == "weak-brake" { BRAKE } else { CLUTCH };
                if let Some(slot) = self.joint_faults(j).unit_plateau_ma.get_mut(unit) {
                    *slot = Some(ma);
                }
            }
            "encoder-error" => {
                let j = joint()?;
                self.joint_faults(j).encoder_error_from_ns = Some(at_ns);
            }
            "encoder-glitch" => {
                let j = joint()?;
                let rate = arg.and_then(parse_rate).ok_or_else(bad)?;
                self.joint_params_mut(j).encoder_noise.glitch_rate = rate;
            }
            "reversed-motor" => {
                if arg.is_some() || value.contains('@') {
                    return Err(bad());
                }
                let j = joint()?;
                self.joint_faults(j).reversed_motor = true;
            }
            "estop-button" => {
                self.faults.estop_button_at_ns = Some(parse_time_ns(value).ok_or_else(bad)?)
            }
            "link-garbage" => {
                let r = parse_rate(value).ok_or_else(bad)?;
                self.faults.link.from_host.garbage_rate = r;
                self.faults.link.to_host.garbage_rate = r;
            }
            "link-drop" => {
                let r = parse_rate(value).ok_or_else(bad)?;
                self.faults.link.from_host.drop_rate = r;
                self.faults.link.to_host.drop_rate = r;
            }
            "link-disappear" => {
                self.faults.link.disappear_at_ns = Some(parse_time_ns(value).ok_or_else(bad)?)
            }
            other => return Err(FaultSpecError::UnknownFault(other.to_string())),
        }
        Ok(())
    }

    fn joint_faults(&mut self, j: usize) -> &mut JointFaults {
        if self.faults.joints.len() <= j {
            self.faults.joints.resize(j + 1, JointFaults::default());
        }
        &mut self.faults.joints[j]
    }

    fn joint_params_mut(&mut self, j: usize) -> &mut JointParams {
        if self.joint_params.len() <= j {
            self.joint_params.resize(j + 1, JointParams::DEFAULT);
        }
        &mut self.joint_params[j]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_documented_spec_applies() {
        let mut c = ArmConfig::default();
        for spec in [
            "bus-bit-error=1e-4",
            "bus-nak=0.01",
            "silent=3@2.5s",
            "stall=1@500ms",
            "overload=2:17@1",
            "weak-brake=4",
            "weak-clutch=5:250",
            "encoder-error=0@3s",
            "encoder-glitch=1:0.001",
            "link-garbage=0.001",
            "link-drop=0.002",
            "link-disappear=10s",
            "reversed-motor=3",
            "estop-button=2.5s",
        ] {
            c.apply_fault_spec(spec)
                .unwrap_or_else(|e| panic!("{spec}: {e}"));
        }
        let f = &c.faults;
        assert_eq!(f.bus.bit_error_rate, 1e-4);
        assert_eq!(f.bus.nak_rate, 0.01);
        assert_eq!(
            f.bus.silent,
            vec![SilentTarget {
                address: 0x23,
                from_ns: 2_500_000_000
            }]
        );
        assert_eq!(f.joints[1].stall_from_ns, Some(500_000_000));
        assert_eq!(f.joints[2].overload_from_ns, Some((1_000_000_000, 17.0)));
        assert_eq!(f.joints[4].unit_plateau_ma, [None, Some(300)]);
        assert_eq!(f.joints[5].unit_plateau_ma, [Some(250), None]);
        assert_eq!(f.joints[0].encoder_error_from_ns, Some(3_000_000_000));
        assert_eq!(c.joint_params[1].encoder_noise.glitch_rate, 0.001);
        assert_eq!(f.link.to_host.garbage_rate, 0.001);
        assert_eq!(f.link.from_host.drop_rate, 0.002);
        assert_eq!(f.link.disappear_at_ns, Some(10_000_000_000));
        assert!(f.joints[3].reversed_motor);
        assert!(!f.joints[2].reversed_motor);
        assert_eq!(f.estop_button_at_ns, Some(2_500_000_000));
    }

    #[test]
    fn bad_specs_are_refused_with_a_reason() {
        let mut c = ArmConfig {
            joints: 3,
            ..ArmConfig::default()
        };
        assert!(matches!(
            c.apply_fault_spec("gremlins=1"),
            Err(FaultSpecError::UnknownFault(_))
        ));
        assert!(matches!(
            c.apply_fault_spec("bus-nak=2"),
            Err(FaultSpecError::BadValue { .. })
        ));
        assert_eq!(
            c.apply_fault_spec("stall=3"),
            Err(FaultSpecError::BadJoint {
                joint: 3,
                joints: 3
            })
        );
        assert!(c.apply_fault_spec("silent=1@-2s").is_err());
        assert!(c.apply_fault_spec("overload=1").is_err());
        assert!(c.apply_fault_spec("overload=1:NaN").is_err());
        assert!(c.apply_fault_spec("reversed-motor=1@2s").is_err());
        assert!(c.apply_fault_spec("reversed-motor=x").is_err());
        assert!(c.apply_fault_spec("estop-button=-1").is_err());
        assert!(c.apply_fault_spec("estop-button=soon").is_err());
        let msg = c.apply_fault_spec("nope").unwrap_err().to_string();
        assert!(msg.contains("bus-bit-error=RATE"), "{msg}");
        assert_eq!(
            c,
            ArmConfig {
                joints: 3,
                ..ArmConfig::default()
            },
            "nothing applied"
        );
    }
}
