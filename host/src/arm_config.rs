//! The arm configuration file: one place for every per-joint limit and
//! setting the host writes to the joints and plans with.
//!
//! A TOML file (`navi.toml` by default, `--arm-config PATH` to choose) with
//! one `[[joint]]` table per joint, in joint order. Every field is optional:
//! a missing field takes the project default from
//! [`navi_protocol::limits`] (the same constants the joint firmware boots
//! with), so an empty file, or no file at all, is the spec's arm. Angles are
//! in degrees in the file (what a person reads off a drawing) and radians
//! everywhere in code; conversion happens here, once, through wire counts,
//! so the limits the host plans with are exactly the ones the joints
//! enforce (q4 and q6 stop at +-179 deg: the encoder wraps at +-180).
//!
//! ```toml
//! # navi.toml
//! [[joint]]            # q1
//! min_deg = -60
//! max_deg = 60
//! max_speed_deg_s = 30
//! max_accel_deg_s2 = 60
//! brake_threshold_ma = 600
//! clutch_threshold_ma = 600
//! hold_tolerance_deg = 0.25
//! hold_time_ms = 20
//! address = 0x20
//! ```
//!
//! An optional `[probe]` table describes the touch probe of the CT
//! registration (thesis 5.2, strategy I: the passive arm's end-effector
//! touches each skin marker):
//!
//! ```toml
//! [probe]
//! tip_in_tool_mm = [0.0, 0.0, 0.0]  # probe tip in the needle/tool frame (NCS)
//! hole_depth_mm = 0.0               # probe tip at the hole's bottom -> sphere centre, along the probe axis
//! ```
//!
//! Defaults ([`ProbeSettings::DEFAULT`]): the probe is the needle held in
//! its guide, so its tip is the NCS origin, and the marker's hole is drilled
//! to the sphere's centre (depth 0). Measure both for a real probe and
//! real markers. The probe axis is the tool x axis (the needle axis, NCS).
//!
//! At connect the host writes each value to its joint with CONFIGURE
//! ([`ArmConfig::configure_items`]) and reads it back (READ_CONFIG), so a
//! joint that refuses a value is reported before any motion.

use std::fmt;
use std::path::Path;

use navi_joint::config::JointConfig;
use navi_protocol::i2c::ConfigItem;
use navi_protocol::limits::{clear_of_wrap, WRAP_MARGIN_COUNTS};
use navi_protocol::{ENCODER_COUNTS_PER_REV, MAX_JOINTS};
use serde::{Deserialize, Serialize};

/// Radians per encoder count.
pub const RAD_PER_COUNT: f64 = core::f64::consts::TAU / ENCODER_COUNTS_PER_REV as f64;
/// Degrees per encoder count.
pub const DEG_PER_COUNT: f64 = 360.0 / ENCODER_COUNTS_PER_REV as f64;

/// Default file name looked up in the working directory.
pub const DEFAULT_FILE: &str = "navi.toml";

/// One joint's settings, in counts and wire units (what the joint stores).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct JointSettings {
    /// 7-bit I2C address.
    pub address: u8,
    /// Lowest allowed angle, counts.
    pub min_counts: i16,
    /// Highest allowed angle, counts.
    pub max_counts: i16,
    /// Speed limit, counts/s.
    pub max_speed_counts_per_s: u16,
    /// Acceleration limit, counts/s^2.
    pub max_accel_counts_per_s2: u16,
    /// Clutch lock threshold, mA.
    pub clutch_threshold_ma: u16,
    /// Brake lock threshold, mA.
    pub brake_threshold_ma: u16,
    /// Hold tolerance, counts.
    pub hold_tolerance_counts: u16,
    /// Hold time, ms.
    pub hold_time_ms: u16,
}

impl JointSettings {
    /// The project defaults for joint `index` (0-based): exactly what the
    /// joint firmware boots with (`JointConfig::for_joint`), so there is no
    /// second copy of a default to drift.
    pub fn default_for(index: usize) -> Self {
        let c = JointConfig::for_joint(index as u8);
        Self {
            address: c.i2c_address,
            min_counts: c.limits.min_angle_counts,
            max_counts: c.limits.max_angle_counts,
            max_speed_counts_per_s: c.limits.max_speed_counts_per_s,
            max_accel_counts_per_s2: c.limits.max_accel_counts_per_s2,
            clutch_threshold_ma: c.brakes[0].threshold_ma,
            brake_threshold_ma: c.brakes[1].threshold_ma,
            hold_tolerance_counts: c.limits.hold_tolerance_counts,
            hold_time_ms: c.limits.hold_time_ms,
        }
    }

    /// Lowest allowed angle, rad (exactly the joint's count limit).
    pub fn min_rad(&self) -> f64 {
        f64::from(self.min_counts) * RAD_PER_COUNT
    }

    /// Highest allowed angle, rad.
    pub fn max_rad(&self) -> f64 {
        f64::from(self.max_counts) * RAD_PER_COUNT
    }

    /// Speed limit, rad/s.
    pub fn max_speed_rad_s(&self) -> f64 {
        f64::from(self.max_speed_counts_per_s) * RAD_PER_COUNT
    }

    /// Acceleration limit, rad/s^2.
    pub fn max_accel_rad_s2(&self) -> f64 {
        f64::from(self.max_accel_counts_per_s2) * RAD_PER_COUNT
    }

    /// The CONFIGURE items that set this joint to these settings, limits
    /// first (the address is not among them: moving a joint's address is
    /// `navi configure --joint N --item address`, never a side effect of
    /// connecting).
    pub fn configure_items(&self) -> [(ConfigItem, u16); 8] {
        [
            (ConfigItem::MinCounts, self.min_counts as u16),
            (ConfigItem::MaxCounts, self.max_counts as u16),
            (ConfigItem::MaxSpeedCountsPerS, self.max_speed_counts_per_s),
            (
                ConfigItem::MaxAccelCountsPerS2,
                self.max_accel_counts_per_s2,
            ),
            (ConfigItem::ClutchThresholdMa, self.clutch_threshold_ma),
            (ConfigItem::BrakeThresholdMa, self.brake_threshold_ma),
            (ConfigItem::HoldToleranceCounts, self.hold_tolerance_counts),
            (ConfigItem::HoldTimeMs, self.hold_time_ms),
        ]
    }
}

/// The touch probe of the CT registration (`[probe]` in the file).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ProbeSettings {
    /// Probe tip in the needle/tool frame (NCS), mm.
    pub tip_in_tool_mm: [f64; 3],
    /// Distance from the probe tip, seated at the bottom of a marker's
    /// hole, to the marker sphere's centre, along the probe axis (tool x), mm.
    pub hole_depth_mm: f64,
}

impl ProbeSettings {
    /// The needle itself as the probe (tip at the NCS origin), holes drilled
    /// to the sphere centres.
    pub const DEFAULT: Self = Self {
        tip_in_tool_mm: [0.0; 3],
        hole_depth_mm: 0.0,
    };
    /// Farthest a probe tip may be from the tool frame origin, mm (farther
    /// is not a probe on this end-effector: a unit mix-up).
    pub const MAX_TIP_OFFSET_MM: f64 = 300.0;
    /// Deepest a marker hole's bottom may sit from the sphere centre, mm.
    pub const MAX_HOLE_DEPTH_MM: f64 = 50.0;
}

impl Default for ProbeSettings {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// The whole arm's configuration.
#[derive(Clone, Debug, PartialEq)]
pub struct ArmConfig {
    /// One entry per joint, in joint order.
    pub joints: [JointSettings; MAX_JOINTS],
    /// The touch probe.
    pub probe: ProbeSettings,
}

impl Default for ArmConfig {
    fn default() -> Self {
        Self {
            joints: core::array::from_fn(JointSettings::default_for),
            probe: ProbeSettings::DEFAULT,
        }
    }
}

/// Why an arm configuration was refused.
#[derive(Debug, Clone, PartialEq)]
pub enum ArmConfigError {
    /// The file could not be read.
    Io {
        /// Path tried.
        path: String,
        /// The OS error, in words.
        reason: String,
    },
    /// The file is not valid TOML or has an unknown field.
    Parse {
        /// Path.
        path: String,
        /// The parser's message (line and column included).
        reason: String,
    },
    /// More `[[joint]]` tables than the arm has joints.
    TooManyJoints {
        /// Tables found.
        found: usize,
    },
    /// A value is outside what the joint can hold or what makes sense.
    BadValue {
        /// Joint number, 1-based (as a person counts: q1..q6).
        joint: usize,
        /// Field name as in the file.
        field: &'static str,
        /// The value given.
        value: f64,
        /// The accepted range, in words.
        allowed: &'static str,
    },
    /// `min_deg` is not below `max_deg`.
    EmptyRange {
        /// Joint number, 1-based.
        joint: usize,
        /// Lower limit, deg.
        min_deg: f64,
        /// Upper limit, deg.
        max_deg: f64,
    },
    /// A value the joint firmware itself would refuse (its own
    /// `JointConfig::validate`, the one table of safety ranges).
    RefusedByJoint {
        /// Joint number, 1-based.
        joint: usize,
        /// The firmware's reason, with the value and its range.
        reason: String,
    },
    /// A `[probe]` value is outside what makes sense.
    BadProbe {
        /// Field name as in the file.
        field: &'static str,
        /// The value given (the offset's length for `tip_in_tool_mm`).
        value: f64,
        /// The accepted range, in words.
        allowed: &'static str,
    },
    /// Two joints share an I2C address.
    DuplicateAddress {
        /// The address.
        address: u8,
        /// The two joints, 1-based.
        joints: (usize, usize),
    },
}

impl fmt::Display for ArmConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Io { path, reason } => write!(f, "cannot read arm configuration {path}: {reason}"),
            Self::Parse { path, reason } => {
                write!(f, "arm configuration {path} is not valid: {reason}")
            }
            Self::TooManyJoints { found } => write!(
                f,
                "arm configuration has {found} [[joint]] tables; the arm has {MAX_JOINTS} joints"
            ),
            Self::BadValue {
                joint,
                field,
                value,
                allowed,
            } => write!(
                f,
                "joint {joint}: {field} = {value} is outside {allowed}; fix it in the arm configuration file"
            ),
            Self::EmptyRange {
                joint,
                min_deg,
                max_deg,
            } => write!(
                f,
                "joint {joint}: min_deg {min_deg} must be below max_deg {max_deg}"
            ),
            Self::RefusedByJoint { joint, reason } => write!(
                f,
                "joint {joint}: {reason} (the joint firmware refuses it); fix it in the arm configuration file"
            ),
            Self::BadProbe {
                field,
                value,
                allowed,
            } => write!(
                f,
                "[probe] {field} = {value} is outside {allowed}; fix it in the arm configuration file"
            ),
            Self::DuplicateAddress { address, joints } => write!(
                f,
                "joints {} and {} both have I2C address {address:#04x}",
                joints.0, joints.1
            ),
        }
    }
}

impl std::error::Error for ArmConfigError {}

/// One `[[joint]]` table as written in the file (every field optional).
#[derive(Clone, Debug, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct JointFile {
    address: Option<u8>,
    min_deg: Option<f64>,
    max_deg: Option<f64>,
    max_speed_deg_s: Option<f64>,
    max_accel_deg_s2: Option<f64>,
    clutch_threshold_ma: Option<u16>,
    brake_threshold_ma: Option<u16>,
    hold_tolerance_deg: Option<f64>,
    hold_time_ms: Option<u16>,
}

#[derive(Clone, Debug, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct ArmFile {
    #[serde(default)]
    joint: Vec<JointFile>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    probe: Option<ProbeFile>,
}

/// The `[probe]` table as written in the file.
#[derive(Clone, Debug, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
struct ProbeFile {
    tip_in_tool_mm: Option<[f64; 3]>,
    hole_depth_mm: Option<f64>,
}

fn probe_settings(file: &ProbeFile) -> Result<ProbeSettings, ArmConfigError> {
    let mut p = ProbeSettings::DEFAULT;
    if let Some(tip) = file.tip_in_tool_mm {
        let len = tip.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(tip.iter().all(|v| v.is_finite()) && len <= ProbeSettings::MAX_TIP_OFFSET_MM) {
            return Err(ArmConfigError::BadProbe {
                field: "tip_in_tool_mm",
                value: len,
                allowed: "finite numbers within 300 mm of the tool frame origin (mm, NCS)",
            });
        }
        p.tip_in_tool_mm = tip;
    }
    if let Some(d) = file.hole_depth_mm {
        if !(d.is_finite() && (0.0..=ProbeSettings::MAX_HOLE_DEPTH_MM).contains(&d)) {
            return Err(ArmConfigError::BadProbe {
                field: "hole_depth_mm",
                value: d,
                allowed: "0..=50 mm",
            });
        }
        p.hole_depth_mm = d;
    }
    Ok(p)
}

fn checked(
    joint: usize,
    field: &'static str,
    value: f64,
    lo: f64,
    hi: f64,
    allowed: &'static str,
) -> Result<f64, ArmConfigError> {
    if value.is_finite() && value >= lo && value <= hi {
        Ok(value)
    } else {
        Err(ArmConfigError::BadValue {
            joint,
            field,
            value,
            allowed,
        })
    }
}

fn deg_to_counts_f(deg: f64) -> i16 {
    (deg / DEG_PER_COUNT)
        .round()
        .clamp(f64::from(i16::MIN), f64::from(i16::MAX)) as i16
}

impl ArmConfig {
    /// Parses the TOML text of an arm configuration (`origin` names it in
    /// errors).
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, ArmConfigError> {
        let file: ArmFile = toml::from_str(text).map_err(|e| ArmConfigError::Parse {
            path: origin.to_string(),
            reason: e.to_string(),
        })?;
        if file.joint.len() > MAX_JOINTS {
            return Err(ArmConfigError::TooManyJoints {
                found: file.joint.len(),
            });
        }
        let mut cfg = Self::default();
        if let Some(p) = &file.probe {
            cfg.probe = probe_settings(p)?;
        }
        for (i, j) in file.joint.iter().enumerate() {
            let n = i + 1;
            let s = &mut cfg.joints[i];
            if let Some(a) = j.address {
                if !(0x08..=0x77).contains(&a) {
                    return Err(ArmConfigError::BadValue {
                        joint: n,
                        field: "address",
                        value: f64::from(a),
                        allowed: "0x08..=0x77 (7-bit addresses I2C does not reserve)",
                    });
                }
                s.address = a;
            }
            let range = "-179..=179 deg (the 16-bit encoder wraps at +-180 deg)";
            let min_deg = match j.min_deg {
                Some(v) => checked(n, "min_deg", v, -180.0, 180.0, range)?,
                None => f64::from(s.min_counts) * DEG_PER_COUNT,
            };
            let max_deg = match j.max_deg {
                Some(v) => checked(n, "max_deg", v, -180.0, 180.0, range)?,
                None => f64::from(s.max_counts) * DEG_PER_COUNT,
            };
            if min_deg >= max_deg {
                return Err(ArmConfigError::EmptyRange {
                    joint: n,
                    min_deg,
                    max_deg,
                });
            }
            s.min_counts = deg_to_counts_f(min_deg);
            s.max_counts = deg_to_counts_f(max_deg);
            if !clear_of_wrap(s.min_counts, s.max_counts) {
                let (field, value) = if s.min_counts < i16::MIN + WRAP_MARGIN_COUNTS {
                    ("min_deg", min_deg)
                } else {
                    ("max_deg", max_deg)
                };
                return Err(ArmConfigError::BadValue {
                    joint: n,
                    field,
                    value,
                    allowed: "-179..=179 deg (the 16-bit encoder wraps at +-180 deg)",
                });
            }
            if let Some(v) = j.max_speed_deg_s {
                // 360 deg/s is far beyond the joint (the step interrupt
                // caps it lower) and keeps the count value inside u16.
                let v = checked(n, "max_speed_deg_s", v, 0.1, 360.0, "0.1..=360 deg/s")?;
                s.max_speed_counts_per_s = (v / DEG_PER_COUNT).round() as u16;
            }
            if let Some(v) = j.max_accel_deg_s2 {
                let v = checked(n, "max_accel_deg_s2", v, 0.1, 360.0, "0.1..=360 deg/s^2")?;
                s.max_accel_counts_per_s2 = (v / DEG_PER_COUNT).round() as u16;
            }
            if let Some(v) = j.clutch_threshold_ma {
                s.clutch_threshold_ma = v;
            }
            if let Some(v) = j.brake_threshold_ma {
                s.brake_threshold_ma = v;
            }
            if let Some(v) = j.hold_tolerance_deg {
                // The range is the firmware's (below); this only keeps the
                // conversion to counts finite and inside u16.
                let v = checked(n, "hold_tolerance_deg", v, 0.0, 360.0, "0..=360 deg")?;
                s.hold_tolerance_counts = (v / DEG_PER_COUNT).round() as u16;
            }
            if let Some(v) = j.hold_time_ms {
                s.hold_time_ms = v;
            }
            // What the joint will do with these values at connect: the same
            // CONFIGURE items in the same order, checked by the firmware's
            // own validate (one table of safety ranges, no copy here).
            let mut joint_cfg = JointConfig::for_joint(i as u8);
            for (item, value) in s.configure_items() {
                joint_cfg
                    .set(item, value)
                    .map_err(|e| ArmConfigError::RefusedByJoint {
                        joint: n,
                        reason: e.to_string(),
                    })?;
            }
        }
        for a in 0..MAX_JOINTS {
            for b in a + 1..MAX_JOINTS {
                if cfg.joints[a].address == cfg.joints[b].address {
                    return Err(ArmConfigError::DuplicateAddress {
                        address: cfg.joints[a].address,
                        joints: (a + 1, b + 1),
                    });
                }
            }
        }
        Ok(cfg)
    }

    /// Reads and parses a file.
    pub fn load(path: &Path) -> Result<Self, ArmConfigError> {
        let origin = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ArmConfigError::Io {
            path: origin.clone(),
            reason: e.to_string(),
        })?;
        Self::from_toml(&text, &origin)
    }

    /// `path` if given (it must exist), else [`DEFAULT_FILE`] in the working
    /// directory if present, else the defaults.
    pub fn load_or_default(path: Option<&Path>) -> Result<Self, ArmConfigError> {
        match path {
            Some(p) => Self::load(p),
            None if Path::new(DEFAULT_FILE).exists() => Self::load(Path::new(DEFAULT_FILE)),
            None => Ok(Self::default()),
        }
    }

    /// Joint angle limits in radians, `(lower, upper)` per joint.
    pub fn limits_rad(&self) -> ([f64; MAX_JOINTS], [f64; MAX_JOINTS]) {
        (
            self.joints.map(|j| j.min_rad()),
            self.joints.map(|j| j.max_rad()),
        )
    }

    /// The file text of this configuration (what `navi config show` prints).
    pub fn to_toml(&self) -> String {
        let file = ArmFile {
            joint: self
                .joints
                .iter()
                .map(|j| JointFile {
                    address: Some(j.address),
                    min_deg: Some(round6(f64::from(j.min_counts) * DEG_PER_COUNT)),
                    max_deg: Some(round6(f64::from(j.max_counts) * DEG_PER_COUNT)),
                    max_speed_deg_s: Some(round6(
                        f64::from(j.max_speed_counts_per_s) * DEG_PER_COUNT,
                    )),
                    max_accel_deg_s2: Some(round6(
                        f64::from(j.max_accel_counts_per_s2) * DEG_PER_COUNT,
                    )),
                    clutch_threshold_ma: Some(j.clutch_threshold_ma),
                    brake_threshold_ma: Some(j.brake_threshold_ma),
                    hold_tolerance_deg: Some(round6(
                        f64::from(j.hold_tolerance_counts) * DEG_PER_COUNT,
                    )),
                    hold_time_ms: Some(j.hold_time_ms),
                })
                .collect(),
            probe: Some(ProbeFile {
                tip_in_tool_mm: Some(self.probe.tip_in_tool_mm),
                hole_depth_mm: Some(self.probe.hole_depth_mm),
            }),
        };
        toml::to_string(&file).unwrap_or_default()
    }
}

fn round6(x: f64) -> f64 {
    (x * 1e6).round() / 1e6
}

#[cfg(test)]
mod tests {
    use super::*;
    use navi_protocol::i2c::JOINT_BASE_ADDR;
    use navi_protocol::limits::deg_to_counts;

    #[test]
    fn values_the_joint_firmware_refuses_are_refused_here() {
        for text in [
            "[[joint]]\nhold_time_ms = 0\n",
            "[[joint]]\nclutch_threshold_ma = 4000\n",
            "[[joint]]\nhold_tolerance_deg = 20\n",
        ] {
            let e = ArmConfig::from_toml(text, "t").unwrap_err();
            assert!(
                matches!(e, ArmConfigError::RefusedByJoint { joint: 1, .. }),
                "{text}: {e}"
            );
        }
    }

    #[test]
    fn defaults_are_the_spec_limits_in_counts() {
        let c = ArmConfig::default();
        assert_eq!(c.joints[0].min_counts, -10_923);
        assert_eq!(c.joints[0].max_counts, 10_923);
        assert_eq!(c.joints[4].max_counts, 21_845);
        assert_eq!(c.joints[5].max_counts, 32_586);
        assert_eq!(c.joints[5].address, JOINT_BASE_ADDR + 5);
        // q6 stops a degree short of the encoder's wrap at pi.
        assert!(c.joints[5].max_rad() < core::f64::consts::PI - 0.017);
        assert!((c.joints[0].max_rad() - 60f64.to_radians()).abs() < RAD_PER_COUNT);
    }

    #[test]
    fn an_empty_file_is_the_default_arm() {
        assert_eq!(ArmConfig::from_toml("", "t").unwrap(), ArmConfig::default());
    }

    #[test]
    fn a_partial_file_overrides_only_what_it_names() {
        let c = ArmConfig::from_toml(
            "[[joint]]\nmax_deg = 45\n[[joint]]\nmax_speed_deg_s = 10\n",
            "t",
        )
        .unwrap();
        assert_eq!(c.joints[0].max_counts, deg_to_counts(45));
        assert_eq!(c.joints[0].min_counts, -10_923);
        assert_eq!(c.joints[1].max_speed_counts_per_s, 1820);
        assert_eq!(c.joints[2], JointSettings::default_for(2));
    }

    #[test]
    fn the_probe_table_is_read_checked_and_defaulted() {
        assert_eq!(ArmConfig::default().probe, ProbeSettings::DEFAULT);
        let c = ArmConfig::from_toml(
            "[probe]\ntip_in_tool_mm = [1.5, -2, 30]\nhole_depth_mm = 2.5\n",
            "t",
        )
        .unwrap();
        assert_eq!(c.probe.tip_in_tool_mm, [1.5, -2.0, 30.0]);
        assert_eq!(c.probe.hole_depth_mm, 2.5);
        assert_eq!(c.joints, ArmConfig::default().joints);
        // One field given: the other keeps its default.
        let c = ArmConfig::from_toml("[probe]\nhole_depth_mm = 1\n", "t").unwrap();
        assert_eq!(c.probe.tip_in_tool_mm, [0.0; 3]);
        assert_eq!(ArmConfig::from_toml(&c.to_toml(), "t").unwrap(), c);
        for (text, field) in [
            ("[probe]\nhole_depth_mm = -1\n", "hole_depth_mm"),
            ("[probe]\nhole_depth_mm = nan\n", "hole_depth_mm"),
            ("[probe]\nhole_depth_mm = 51\n", "hole_depth_mm"),
            ("[probe]\ntip_in_tool_mm = [0, 0, 400]\n", "tip_in_tool_mm"),
            ("[probe]\ntip_in_tool_mm = [0, inf, 0]\n", "tip_in_tool_mm"),
        ] {
            let e = ArmConfig::from_toml(text, "t").unwrap_err();
            assert!(
                matches!(e, ArmConfigError::BadProbe { field: f, .. } if f == field),
                "{text}: {e}"
            );
            assert!(e.to_string().contains(field), "{e}");
        }
        let e = ArmConfig::from_toml("[probe]\ntip_mm = [0, 0, 0]\n", "t").unwrap_err();
        assert!(matches!(e, ArmConfigError::Parse { .. }), "{e}");
        let e = ArmConfig::from_toml("[probe]\ntip_in_tool_mm = [0, 0]\n", "t").unwrap_err();
        assert!(matches!(e, ArmConfigError::Parse { .. }), "{e}");
    }

    #[test]
    fn round_trips_through_its_own_text() {
        let c = ArmConfig::from_toml("[[joint]]\nmin_deg = -30.5\n", "t").unwrap();
        assert_eq!(ArmConfig::from_toml(&c.to_toml(), "t").unwrap(), c);
    }

    #[test]
    fn bad_values_are_refused_with_the_field_and_range() {
        let e = ArmConfig::from_toml("[[joint]]\nmax_deg = 200\n", "t").unwrap_err();
        assert!(e.to_string().contains("joint 1: max_deg = 200"), "{e}");
        // At the wrap: refused, the joint would read the other end.
        let e = ArmConfig::from_toml(
            "[[joint]]\n[[joint]]\n[[joint]]\n[[joint]]\nmax_deg = 180\n",
            "t",
        )
        .unwrap_err();
        assert!(e.to_string().contains("joint 4: max_deg = 180"), "{e}");
        let e = ArmConfig::from_toml("[[joint]]\nmin_deg = 10\nmax_deg = 5\n", "t").unwrap_err();
        assert!(
            matches!(e, ArmConfigError::EmptyRange { joint: 1, .. }),
            "{e}"
        );
        let e = ArmConfig::from_toml("[[joint]]\nmax_speed_deg_s = nan\n", "t").unwrap_err();
        assert!(matches!(
            e,
            ArmConfigError::BadValue {
                field: "max_speed_deg_s",
                ..
            }
        ));
        let e = ArmConfig::from_toml("[[joint]]\nspeed = 3\n", "t").unwrap_err();
        assert!(matches!(e, ArmConfigError::Parse { .. }), "{e}");
        let e = ArmConfig::from_toml("[[joint]]\naddress = 0x21\n", "t").unwrap_err();
        assert!(matches!(
            e,
            ArmConfigError::DuplicateAddress {
                address: 0x21,
                joints: (1, 2)
            }
        ));
        let seven = "[[joint]]\n".repeat(7);
        assert!(matches!(
            ArmConfig::from_toml(&seven, "t"),
            Err(ArmConfigError::TooManyJoints { found: 7 })
        ));
    }
}
