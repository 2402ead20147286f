//! The emulator's RTDE server: one session per connection. It answers `V`
//! (accepts protocol 2 only), `v` (every time it is asked; ur-rtde asks
//! twice), `O` with the RTDE guide's variable types (`NOT_FOUND` for names
//! it does not know, and then recipe id 0: no recipe is set up), `S`/`P`,
//! and streams `U` packages at the recipe's frequency (500 Hz divided by an
//! integer). `I` (input recipes) is refused: every name `NOT_FOUND`, id 0 —
//! the emulator takes motion over URScript only. Bad bytes end the session
//! with an `M` text message saying why.

use super::codec::{self, ClientMessage, ControllerMessage, Value, VarType};
use crate::sim::{Shared, Snapshot};
use std::io::{Read, Write};
use std::net::{Shutdown, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Control rate (Hz) the recipe frequency divides.
const RATE_HZ: f64 = 500.0;

fn register_index(name: &str, prefix: &str) -> Option<u32> {
    let n: u32 = name.strip_prefix(prefix)?.parse().ok()?;
    (n <= 47).then_some(n)
}

/// The value of output variable `name` in `s`, None if unknown. The table
/// is the RTDE guide's names and types (what ur-rtde 1.6.5 asks, and more).
pub fn value(name: &str, s: &Snapshot) -> Option<Value> {
    use Value::*;
    let robot_status_bits = {
        let power = s.robot_mode.raw() >= 4;
        let running = s.runtime_state == super::RuntimeState::Playing;
        (power as u32) | ((running as u32) << 1)
    };
    let safety_status_bits = {
        use super::SafetyMode as M;
        let bit = match s.safety_mode {
            M::Normal => 0,
            M::Reduced => 1,
            M::ProtectiveStop => 2,
            M::Recovery => 3,
            M::SafeguardStop => 4,
            M::SystemEmergencyStop => 5,
            M::RobotEmergencyStop => 6,
            M::Violation => 8,
            M::Fault => 9,
            _ => 10,
        };
        let stopped = if bit >= 2 { 1 << 10 } else { 0 };
        let estop = if bit == 5 || bit == 6 { 1 << 7 } else { 0 };
        (1u32 << bit) | stopped | estop
    };
    Some(match name {
        "timestamp" => Double(s.timestamp_s),
        "actual_execution_time" => Double(0.1),
        "speed_scaling" | "target_speed_fraction" => Double(1.0),
        "actual_momentum" | "actual_robot_current" | "payload" => Double(0.0),
        "actual_main_voltage" | "actual_robot_voltage" => Double(48.0),
        "standard_analog_input0"
        | "standard_analog_input1"
        | "standard_analog_output0"
        | "standard_analog_output1"
        | "tool_analog_input0"
        | "tool_analog_input1"
        | "tool_output_current"
        | "tool_temperature" => Double(0.0),
        "tool_output_voltage" => Int32(0),
        "target_q" => Vector6d(s.target_q),
        "target_qd" => Vector6d(s.target_qd),
        "target_qdd" => Vector6d(s.target_qdd),
        "actual_q" => Vector6d(s.actual_q),
        "actual_qd" => Vector6d(s.actual_qd),
        "actual_TCP_pose" | "target_TCP_pose" => Vector6d(s.tcp_pose),
        "actual_TCP_speed" | "target_TCP_speed" => Vector6d(s.tcp_speed),
        "target_current"
        | "target_moment"
        | "actual_current"
        | "joint_control_output"
        | "actual_TCP_force"
        | "ft_raw_wrench"
        | "payload_inertia" => Vector6d([0.0; 6]),
        "joint_temperatures" => Vector6d([25.0; 6]),
        "actual_joint_voltage" => Vector6d([48.0; 6]),
        "actual_tool_accelerometer" => Vector3d([0.0, 0.0, 9.81]),
        "payload_cog" | "elbow_position" | "elbow_velocity" => Vector3d([0.0; 3]),
        "actual_digital_input_bits" | "actual_digital_output_bits" => Uint64(0),
        "actual_configurable_digital_input_bits" | "actual_configurable_digital_output_bits" => {
            Uint64(0)
        }
        "robot_mode" => Int32(s.robot_mode.raw()),
        "safety_mode" => Int32(s.safety_mode.raw()),
        "safety_status" => Int32(s.safety_mode.raw()),
        "joint_mode" => Vector6Int32([253; 6]), // JOINT_RUNNING_MODE
        "runtime_state" => Uint32(s.runtime_state.raw()),
        "robot_status_bits" => Uint32(robot_status_bits),
        "safety_status_bits" => Uint32(safety_status_bits),
        "output_bit_registers0_to_31" | "output_bit_registers32_to_63" => Uint32(0),
        "tool_mode" | "tool_analog_input_types" | "tool_output_mode" => Uint32(0),
        n if register_index(n, "output_int_register_").is_some() => Int32(0),
        n if register_index(n, "output_double_register_").is_some() => Double(0.0),
        _ => return None,
    })
}

/// Type of output variable `name`.
pub fn var_type(name: &str) -> Option<VarType> {
    let zero = Snapshot {
        timestamp_s: 0.0,
        target_q: [0.0; 6],
        target_qd: [0.0; 6],
        target_qdd: [0.0; 6],
        actual_q: [0.0; 6],
        actual_qd: [0.0; 6],
        tcp_pose: [0.0; 6],
        tcp_speed: [0.0; 6],
        robot_mode: super::RobotMode::Running,
        safety_mode: super::SafetyMode::Normal,
        runtime_state: super::RuntimeState::Stopped,
    };
    value(name, &zero).map(|v| v.var_type())
}

struct Recipe {
    id: u8,
    names: Vec<String>,
    divisor: u64,
}

struct Session {
    recipe: Mutex<Option<Recipe>>,
    started: AtomicBool,
    closed: AtomicBool,
}

fn send(w: &Mutex<TcpStream>, m: &ControllerMessage) -> bool {
    let mut g = w.lock().unwrap_or_else(|p| p.into_inner());
    g.write_all(&m.encode()).is_ok()
}

/// Serves one RTDE connection until it closes, is dropped, or the emulator stops.
pub(crate) fn session(stream: TcpStream, shared: Arc<Shared>) {
    let Ok(writer) = stream.try_clone() else {
        return;
    };
    let writer = Arc::new(Mutex::new(writer));
    let state = Arc::new(Session {
        recipe: Mutex::new(None),
        started: AtomicBool::new(false),
        closed: AtomicBool::new(false),
    });
    let publisher = {
        let (w, st, sh) = (writer.clone(), state.clone(), shared.clone());
        let Ok(closer) = stream.try_clone() else {
            return;
        };
        std::thread::Builder::new()
            .name("ur5-sim-rtde-pub".into())
            .spawn(move || publish(&w, &st, &sh, closer))
    };
    read_requests(stream, &writer, &state, &shared);
    state.closed.store(true, Ordering::SeqCst);
    if let Ok(h) = publisher {
        let _ = h.join();
    }
}

fn read_requests(mut stream: TcpStream, w: &Mutex<TcpStream>, st: &Session, shared: &Shared) {
    let mut buf = Vec::new();
    let mut chunk = [0u8; 4096];
    let mut next_id = 1u8;
    loop {
        let n = match stream.read(&mut chunk) {
            Ok(0) | Err(_) => return,
            Ok(n) => n,
        };
        buf.extend_from_slice(&chunk[..n]);
        loop {
            let (code, payload, used) = match codec::split_packet(&buf) {
                Ok(Some(p)) => p,
                Ok(None) => break,
                Err(e) => return fail(w, &stream, e),
            };
            let msg = match ClientMessage::decode(code, payload) {
                Ok(m) => m,
                Err(e) => return fail(w, &stream, e),
            };
            buf.drain(..used);
            let reply = match msg {
                ClientMessage::RequestProtocolVersion(v) => {
                    Some(ControllerMessage::ProtocolVersionAccepted(v == codec::PROTOCOL_VERSION))
                }
                ClientMessage::GetUrcontrolVersion => {
                    Some(ControllerMessage::UrcontrolVersion(shared.version))
                }
                ClientMessage::SetupOutputs {
                    frequency_hz,
                    names,
                } => {
                    let names: Vec<String> = names
                        .split(',')
                        .map(str::trim)
                        .filter(|n| !n.is_empty())
                        .map(String::from)
                        .collect();
                    let types: Vec<&str> = names
                        .iter()
                        .map(|n| var_type(n).map_or("NOT_FOUND", |t| t.name()))
                        .collect();
                    let ok = !names.is_empty() && !types.contains(&"NOT_FOUND");
                    let f = if frequency_hz.is_finite() && frequency_hz > 0.0 {
                        frequency_hz.min(RATE_HZ)
                    } else {
                        RATE_HZ
                    };
                    let id = if ok {
                        let id = next_id;
                        next_id = next_id.wrapping_add(1).max(1);
                        *st.recipe.lock().unwrap_or_else(|p| p.into_inner()) = Some(Recipe {
                            id,
                            names,
                            divisor: (RATE_HZ / f).round().max(1.0) as u64,
                        });
                        id
                    } else {
                        0
                    };
                    Some(ControllerMessage::OutputSetup {
                        recipe_id: id,
                        types: types.join(","),
                    })
                }
                ClientMessage::SetupInputs { names } => {
                    let types: Vec<&str> = names
                        .split(',')
                        .filter(|n| !n.trim().is_empty())
                        .map(|_| "NOT_FOUND")
                        .collect();
                    Some(ControllerMessage::InputSetup {
                        recipe_id: 0,
                        types: types.join(","),
                    })
                }
                ClientMessage::Start => {
                    let ok = st
                        .recipe
                        .lock()
                        .unwrap_or_else(|p| p.into_inner())
                        .is_some();
                    st.started.store(ok, Ordering::SeqCst);
                    Some(ControllerMessage::Started(ok))
                }
                ClientMessage::Pause => {
                    st.started.store(false, Ordering::SeqCst);
                    Some(ControllerMessage::Paused(true))
                }
                ClientMessage::Data { recipe_id, .. } => Some(ControllerMessage::Text {
                    message: format!(
                        "input recipe {recipe_id} not set up: the emulator takes no RTDE inputs (use URScript on the script port)"
                    ),
                    source: "emulator".into(),
                    level: 2,
                }),
                ClientMessage::Text { .. } => None,
            };
            if let Some(r) = reply {
                if !send(w, &r) {
                    return;
                }
            }
        }
        if buf.len() > 2 * codec::MAX_PACKET_BYTES {
            return;
        }
    }
}

fn fail(w: &Mutex<TcpStream>, stream: &TcpStream, e: codec::RtdeError) {
    let _ = send(
        w,
        &ControllerMessage::Text {
            message: format!("{e}; closing the connection"),
            source: "emulator".into(),
            level: 3,
        },
    );
    let _ = stream.shutdown(Shutdown::Both);
}

fn publish(w: &Mutex<TcpStream>, st: &Session, shared: &Shared, closer: TcpStream) {
    let generation = shared.drop_generation.load(Ordering::SeqCst);
    let mut late_seen = shared.late.lock().map(|g| g.0).unwrap_or(0);
    let mut last = shared.published.lock().map(|p| p.tick).unwrap_or(0);
    while !st.closed.load(Ordering::SeqCst) {
        if shared.stop.load(Ordering::Relaxed)
            || shared.drop_generation.load(Ordering::SeqCst) != generation
        {
            let _ = closer.shutdown(Shutdown::Both);
            return;
        }
        for (tick, snap) in shared.wait_ticks(last, Duration::from_millis(50)) {
            last = tick;
            if !st.started.load(Ordering::SeqCst) {
                continue;
            }
            let packet = {
                let g = st.recipe.lock().unwrap_or_else(|p| p.into_inner());
                let Some(r) = g.as_ref() else { continue };
                if tick % r.divisor != 0 {
                    continue;
                }
                let mut payload = Vec::with_capacity(r.names.len() * 48);
                for n in &r.names {
                    if let Some(v) = value(n, &snap) {
                        v.encode(&mut payload);
                    }
                }
                ControllerMessage::Data {
                    recipe_id: r.id,
                    payload,
                }
            };
            let (late_gen, delay) = *shared.late.lock().unwrap_or_else(|p| p.into_inner());
            if late_gen != late_seen {
                late_seen = late_gen;
                std::thread::sleep(delay);
            }
            if !send(w, &packet) {
                let _ = closer.shutdown(Shutdown::Both);
                return;
            }
        }
    }
}
#[cfg(test)]
mod tests {
    use super::*;

    /// The spec table (`ur-rtde` 1.6.5 against 5.11.1 asks these 58).
    pub const UR_RTDE_VARIABLES: [(&str, &str); 58] = [
        ("timestamp", "DOUBLE"),
        ("target_q", "VECTOR6D"),
        ("target_qd", "VECTOR6D"),
        ("target_qdd", "VECTOR6D"),
        ("target_current", "VECTOR6D"),
        ("target_moment", "VECTOR6D"),
        ("actual_q", "VECTOR6D"),
        ("actual_qd", "VECTOR6D"),
        ("actual_current", "VECTOR6D"),
        ("joint_control_output", "VECTOR6D"),
        ("actual_TCP_pose", "VECTOR6D"),
        ("actual_TCP_speed", "VECTOR6D"),
        ("actual_TCP_force", "VECTOR6D"),
        ("target_TCP_pose", "VECTOR6D"),
        ("target_TCP_speed", "VECTOR6D"),
        ("actual_digital_input_bits", "UINT64"),
        ("joint_temperatures", "VECTOR6D"),
        ("actual_execution_time", "DOUBLE"),
        ("robot_mode", "INT32"),
        ("joint_mode", "VECTOR6INT32"),
        ("safety_mode", "INT32"),
        ("actual_tool_accelerometer", "VECTOR3D"),
        ("speed_scaling", "DOUBLE"),
        ("target_speed_fraction", "DOUBLE"),
        ("actual_momentum", "DOUBLE"),
        ("actual_main_voltage", "DOUBLE"),
        ("actual_robot_voltage", "DOUBLE"),
        ("actual_robot_current", "DOUBLE"),
        ("actual_joint_voltage", "VECTOR6D"),
        ("actual_digital_output_bits", "UINT64"),
        ("runtime_state", "UINT32"),
        ("robot_status_bits", "UINT32"),
        ("safety_status_bits", "UINT32"),
        ("standard_analog_input0", "DOUBLE"),
        ("standard_analog_input1", "DOUBLE"),
        ("standard_analog_output0", "DOUBLE"),
        ("standard_analog_output1", "DOUBLE"),
        ("ft_raw_wrench", "VECTOR6D"),
        ("payload", "DOUBLE"),
        ("payload_cog", "VECTOR3D"),
        ("payload_inertia", "VECTOR6D"),
        ("output_int_register_2", "INT32"),
        ("output_int_register_12", "INT32"),
        ("output_int_register_13", "INT32"),
        ("output_int_register_14", "INT32"),
        ("output_int_register_15", "INT32"),
        ("output_int_register_16", "INT32"),
        ("output_int_register_17", "INT32"),
        ("output_int_register_18", "INT32"),
        ("output_int_register_19", "INT32"),
        ("output_double_register_12", "DOUBLE"),
        ("output_double_register_13", "DOUBLE"),
        ("output_double_register_14", "DOUBLE"),
        ("output_double_register_15", "DOUBLE"),
        ("output_double_register_16", "DOUBLE"),
        ("output_double_register_17", "DOUBLE"),
        ("output_double_register_18", "DOUBLE"),
        ("output_double_register_19", "DOUBLE"),
    ];

    #[test]
    fn every_ur_rtde_variable_has_the_guide_type() {
        for (name, ty) in UR_RTDE_VARIABLES {
            assert_eq!(var_type(name).map(|t| t.name()), Some(ty), "{name}");
        }
        assert_eq!(var_type("no_such_variable"), None);
        assert_eq!(var_type("output_int_register_48"), None);
    }
}
