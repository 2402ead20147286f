//! The emulated controller over its sockets (ephemeral ports, so these run
//! in parallel): RTDE negotiation and rate, URScript motion, refusals,
//! fault injection, and the servo loop converging, stopping on a
//! protective stop and on a stale twist source.
#![allow(clippy::needless_range_loop)]

use navi_ur5::client::{Ur5Client, Ur5Error};
use navi_ur5::kinematics::{self, Twist};
use navi_ur5::primary::PrimaryMessage;
use navi_ur5::rtde::client::{ClientError, RtdeClient};
use navi_ur5::rtde::{RuntimeState, SafetyMode};
use navi_ur5::servo::{self, PoseTarget, ServoConfig, StopReason, TwistSample};
use navi_ur5::sim::{Sim, SimConfig};
use navi_ur5::urscript::{Command, Target};
use std::time::{Duration, Instant};

const T: Duration = Duration::from_secs(2);

fn sim() -> Sim {
    Sim::start(SimConfig {
        rtde_port: 0,
        script_port: 0,
        ..SimConfig::default()
    })
    .expect("emulator starts")
}

fn client(s: &Sim) -> Ur5Client {
    Ur5Client::connect(s.rtde_addr(), s.script_addr(), T).expect("client connects")
}

#[test]
fn rtde_negotiates_and_streams_at_500_hz() {
    let s = sim();
    let mut c = RtdeClient::connect(s.rtde_addr(), T).unwrap();
    assert_eq!(c.controller_version()[0], 5);
    assert_eq!(c.frequency_hz(), 500.0);
    let first = c.recv_state(T).unwrap();
    let mut last = first;
    for _ in 0..100 {
        last = c.recv_state(T).unwrap();
    }
    // Controller time advances 2 ms per package (no package skipped).
    let dt = last.timestamp_s - first.timestamp_s;
    assert!((dt - 0.2).abs() < 1e-6, "{dt}");
    assert_eq!(last.safety_mode, SafetyMode::Normal);
    assert_eq!(last.actual_q_rad, SimConfig::default().initial_q_rad);
}

#[test]
fn movej_over_the_script_port_moves_the_rtde_state() {
    let s = sim();
    let mut c = client(&s);
    let goal = [0.3, -1.2, 1.4, -1.6, -1.5, 0.4];
    let st = c
        .run_and_wait(
            &[Command::Movej {
                target: Target::Joints(goal),
                a: 3.0,
                v: 1.5,
                t: 0.0,
                r: 0.0,
            }],
            Duration::from_secs(10),
        )
        .unwrap();
    for i in 0..6 {
        assert!(
            (st.actual_q_rad[i] - goal[i]).abs() < 1e-5,
            "{:?}",
            st.actual_q_rad
        );
    }
    let pose = kinematics::flange_in_base(&goal).to_ur_vector();
    for i in 0..6 {
        assert!((st.actual_tcp_pose[i] - pose[i]).abs() < 1e-6);
    }
}

#[test]
fn unsupported_script_is_answered_as_an_error() {
    let s = sim();
    let mut c = client(&s);
    c.script.send_raw("set_digital_out(0, True)\n").unwrap();
    let deadline = Instant::now() + T;
    let text = loop {
        match c.script.wait_message(Duration::from_millis(200)) {
            Some(Ok(PrimaryMessage::RuntimeException { text, .. })) => break text,
            _ if Instant::now() > deadline => panic!("no error message"),
            _ => {}
        }
    };
    assert!(
        text.starts_with("compile_error_name_not_found:set_digital_out"),
        "{text}"
    );
    c.script
        .send_raw("def p():\n  movej([0,0,0,0,0,0]\nend\n")
        .unwrap();
    let deadline = Instant::now() + T;
    let text = loop {
        match c.script.wait_message(Duration::from_millis(200)) {
            Some(Ok(PrimaryMessage::RuntimeException { text, .. })) => break text,
            _ if Instant::now() > deadline => panic!("no error message"),
            _ => {}
        }
    };
    assert!(text.starts_with("syntax_error_on_line:2:"), "{text}");
    // Nothing moved.
    assert_eq!(
        c.state().unwrap().actual_q_rad,
        SimConfig::default().initial_q_rad
    );
}

#[test]
fn protective_stop_is_reported_in_words_and_stops_motion() {
    let s = sim();
    let mut c = client(&s);
    c.script
        .send(&[Command::Speedj {
            qd: [0.3, 0.0, 0.0, 0.0, 0.0, 0.0],
            a: 2.0,
            t: None,
        }])
        .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    s.protective_stop();
    let err = c.run_and_wait(&[Command::Stopj { a: 1.0 }], T).unwrap_err();
    assert!(
        matches!(&err, Ur5Error::Safety(w) | Ur5Error::Program(w) if w.contains("protective stop")),
        "{err}"
    );
    std::thread::sleep(Duration::from_millis(200));
    let st = c.state().unwrap();
    assert_eq!(st.safety_mode, SafetyMode::ProtectiveStop);
    assert!(st.actual_qd_rad_s.iter().all(|v| *v == 0.0));
    assert_eq!(st.runtime_state, RuntimeState::Stopped);
    assert_eq!(st.safety_event().unwrap(), "safety mode: protective stop");
}

#[test]
fn dropped_connection_and_late_packet_are_seen_by_the_client() {
    let s = sim();
    let mut c = RtdeClient::connect(s.rtde_addr(), T).unwrap();
    c.recv_state(T).unwrap();
    s.late_packet(Duration::from_millis(300));
    // Drain until the delay hits: one gap of about 300 ms between packages.
    let mut max_gap = Duration::ZERO;
    let mut prev = Instant::now();
    for _ in 0..200 {
        c.recv_state(T).unwrap();
        max_gap = max_gap.max(prev.elapsed());
        prev = Instant::now();
    }
    assert!(max_gap >= Duration::from_millis(250), "{max_gap:?}");
    // The short timeout reports it as a timeout.
    s.late_packet(Duration::from_millis(300));
    let timed_out = (0..500).any(|_| {
        matches!(
            c.recv_state(Duration::from_millis(100)),
            Err(ClientError::Timeout { .. })
        )
    });
    assert!(timed_out);
    s.drop_connections();
    let err = (0..1000)
        .find_map(|_| c.recv_state(T).err())
        .expect("connection drops");
    assert!(
        matches!(err, ClientError::Closed | ClientError::Io { .. }),
        "{err}"
    );
}

#[test]
fn servo_converges_to_a_target_pose() {
    let s = sim();
    let mut c = client(&s);
    let q0 = SimConfig::default().initial_q_rad;
    let mut target = kinematics::flange_in_base(&q0);
    target.translation_mm.x += 40.0;
    target.translation_mm.z -= 30.0;
    let mut source = PoseTarget::new(target);
    let report = servo::run(
        &mut c.rtde,
        &mut c.script,
        &mut source,
        ServoConfig::default(),
        Duration::from_secs(15),
    );
    assert_eq!(report.reason, StopReason::Finished, "{report:?}");
    std::thread::sleep(Duration::from_millis(300));
    let st = c.state().unwrap();
    let (dp, dr) = kinematics::flange_in_base(&st.actual_q_rad).distance_to(&target);
    assert!(dp < 1.0 && dr < 0.01, "{dp} mm {dr} rad");
    assert!(st.actual_qd_rad_s.iter().all(|v| v.abs() < 1e-9));
}

#[test]
fn servo_stops_on_a_protective_stop() {
    let s = sim();
    let mut c = client(&s);
    let t0 = Instant::now();
    let mut source = move |now: Instant, _: &navi_ur5::rtde::RobotState| {
        Some(TwistSample {
            twist: Twist {
                linear_mm_s: [20.0, 0.0, 0.0],
                angular_rad_s: [0.0; 3],
            },
            stamp: now,
        })
    };
    let sim_ref = &s;
    std::thread::scope(|sc| {
        sc.spawn(move || {
            std::thread::sleep(Duration::from_millis(500));
            sim_ref.protective_stop();
        });
        let report = servo::run(
            &mut c.rtde,
            &mut c.script,
            &mut source,
            ServoConfig::default(),
            Duration::from_secs(10),
        );
        assert!(
            matches!(&report.reason, StopReason::Safety(w) if w.contains("protective stop")),
            "{report:?}"
        );
        assert!(report.elapsed < Duration::from_secs(5));
        assert!(t0.elapsed() >= Duration::from_millis(500));
    });
    std::thread::sleep(Duration::from_millis(300));
    let st = c.state().unwrap();
    assert!(st.actual_qd_rad_s.iter().all(|v| *v == 0.0));
}

#[test]
fn servo_stops_when_the_twist_goes_stale() {
    let s = sim();
    let mut c = client(&s);
    let t0 = Instant::now();
    // Fresh samples for 300 ms, then the tracker stalls (stamps stop advancing).
    let mut source = move |now: Instant, _: &navi_ur5::rtde::RobotState| {
        let stamp = if now - t0 < Duration::from_millis(300) {
            now
        } else {
            t0 + Duration::from_millis(300)
        };
        Some(TwistSample {
            twist: Twist {
                linear_mm_s: [0.0, 20.0, 0.0],
                angular_rad_s: [0.0; 3],
            },
            stamp,
        })
    };
    let cfg = ServoConfig::default();
    let report = servo::run(
        &mut c.rtde,
        &mut c.script,
        &mut source,
        cfg,
        Duration::from_secs(10),
    );
    assert!(
        matches!(report.reason, StopReason::Deadman { age_ms } if age_ms >= 200),
        "{report:?}"
    );
    // Stopped about deadman after the stall (bounded loosely: shared machine).
    assert!(report.elapsed < Duration::from_millis(300) + cfg.deadman + Duration::from_millis(700));
    std::thread::sleep(Duration::from_millis(500));
    let st = c.state().unwrap();
    assert!(
        st.actual_qd_rad_s.iter().all(|v| v.abs() < 1e-9),
        "{:?}",
        st.actual_qd_rad_s
    );
}
