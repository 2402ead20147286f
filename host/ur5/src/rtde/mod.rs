//! RTDE, the UR controller's real-time data exchange (TCP 30004, protocol
//! version 2): the wire codec ([`codec`]), the client that negotiates a
//! state recipe and reads data packages ([`client`]), and the emulator's
//! server ([`server`]) with the RTDE guide's variable names and types.
//! The mode enums here turn the controller's integers into words.

pub mod client;
pub mod codec;
pub mod server;

/// The RTDE port; ur-rtde cannot be told another one.
pub const RTDE_PORT: u16 = 30004;

macro_rules! int_enum {
    ($(#[$m:meta])* $name:ident : $repr:ty { $($var:ident = $val:expr => $words:expr),* $(,)? }) => {
        $(#[$m])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
        pub enum $name {
            $($var,)*
            /// A value this crate does not know.
            Unknown($repr),
        }
        impl $name {
            pub fn from_raw(v: $repr) -> Self {
                match v {
                    $($val => $name::$var,)*
                    other => $name::Unknown(other),
                }
            }
            pub fn raw(self) -> $repr {
                match self {
                    $($name::$var => $val,)*
                    $name::Unknown(v) => v,
                }
            }
            /// Words for a person.
            pub fn words(self) -> String {
                match self {
                    $($name::$var => $words.to_string(),)*
                    $name::Unknown(v) => format!("unknown ({v})"),
                }
            }
        }
        impl core::fmt::Display for $name {
            fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
                f.write_str(&self.words())
            }
        }
    };
}

int_enum!(
    /// `robot_mode` (RTDE guide).
    RobotMode: i32 {
        NoController = -1 => "no controller",
        Disconnected = 0 => "disconnected",
        ConfirmSafety = 1 => "confirm safety",
        Booting = 2 => "booting",
        PowerOff = 3 => "power off",
        PowerOn = 4 => "power on",
        Idle = 5 => "idle (brakes released, not running)",
        Backdrive = 6 => "backdrive",
        Running = 7 => "running",
        UpdatingFirmware = 8 => "updating firmware",
    }
);

int_enum!(
    /// `safety_mode` (RTDE guide).
    SafetyMode: i32 {
        Normal = 1 => "normal",
        Reduced = 2 => "reduced",
        ProtectiveStop = 3 => "protective stop",
        Recovery = 4 => "recovery",
        SafeguardStop = 5 => "safeguard stop",
        SystemEmergencyStop = 6 => "system emergency stop",
        RobotEmergencyStop = 7 => "robot emergency stop",
        Violation = 8 => "safety violation",
        Fault = 9 => "safety fault",
        ValidateJointId = 10 => "validate joint id",
        UndefinedSafetyMode = 11 => "undefined safety mode",
        AutomaticModeSafeguardStop = 12 => "automatic-mode safeguard stop",
        SystemThreePositionEnablingStop = 13 => "three-position enabling stop",
    }
);

int_enum!(
    /// `runtime_state` (RTDE guide).
    RuntimeState: u32 {
        Stopping = 0 => "stopping",
        Stopped = 1 => "stopped",
        Playing = 2 => "playing",
        Pausing = 3 => "pausing",
        Paused = 4 => "paused",
        Resuming = 5 => "resuming",
    }
);

impl SafetyMode {
    /// Modes in which the robot may move.
    pub fn allows_motion(self) -> bool {
        matches!(self, SafetyMode::Normal | SafetyMode::Reduced)
    }
}

impl RobotMode {
    pub fn allows_motion(self) -> bool {
        self == RobotMode::Running
    }
}

/// The state recipe the client asks for.
pub const STATE_RECIPE: [&str; 7] = [
    "timestamp",
    "actual_q",
    "actual_qd",
    "actual_TCP_pose",
    "robot_mode",
    "safety_mode",
    "runtime_state",
];

/// One received state data package, in the controller's units (rad, m).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct RobotState {
    /// Controller time since boot (s).
    pub timestamp_s: f64,
    pub actual_q_rad: [f64; 6],
    pub actual_qd_rad_s: [f64; 6],
    /// `[x, y, z (m), rx, ry, rz (rotation vector, rad)]` of the TCP in base.
    pub actual_tcp_pose: [f64; 6],
    pub robot_mode: RobotMode,
    pub safety_mode: SafetyMode,
    pub runtime_state: RuntimeState,
}

impl RobotState {
    /// A reason to stop everything, in words, or None when the robot may move.
    pub fn safety_event(&self) -> Option<String> {
        if !self.safety_mode.allows_motion() {
            Some(format!("safety mode: {}", self.safety_mode))
        } else if !self.robot_mode.allows_motion() {
            Some(format!("robot mode: {}", self.robot_mode))
        } else {
            None
        }
    }
}
