//! Physics speed: a 6-joint arm at the 10 us step. Each iteration emulates
//! 10 ms (1000 steps x 6 joints) with every joint moving (STEP pulses at
//! 20 kHz through an engaged clutch) and one brake motor running, so the
//! slow paths are included. Emulated seconds per wall second =
//! 10 ms / reported time per iteration (target >= 10x).
//!
//! The `arm` group does the same for the whole arm with the real cores.
//!
//! Before the criterion groups it prints the README's figures, one line
//! each starting with `figure`: emulated seconds per wall second (median
//! and range of 5 runs of 1 s emulated, one thread) for the physics alone,
//! the whole arm idle and the whole arm moving all six joints. They are
//! measurements of this machine (a shared or loaded one reads lower).
//!
//! Run: `cargo bench -p navi-hil --bench physics` (figures only:
//! `cargo bench -p navi-hil --bench physics -- figures-only`)

use std::time::{Duration, Instant};

use criterion::{criterion_group, BatchSize, Criterion, Throughput};
use embedded_hal::digital::OutputPin;
use navi_hil::physics::{
    default_encoder_frame, BrakeStart, JointIo, JointParams, JointPhysics, BRAKE, DEFAULT_STEP_NS,
};

const JOINTS: usize = 6;
const STEPS_PER_ITER: u64 = 1000; // 10 ms at 10 us

fn arm() -> Vec<(JointPhysics, JointIo)> {
    (0..JOINTS)
        .map(|i| {
            let params = JointParams {
                units_start: [BrakeStart::Locked, BrakeStart::Released],
                ..JointParams::DEFAULT
            };
            let (p, mut io) = JointPhysics::new(params, i as u64, default_encoder_frame);
            io.enable.set_low().unwrap();
            io.dir.set_high().unwrap();
            if i == 0 {
                // One brake motor running (locking) the whole time.
                io.bridge[BRAKE][0].set_high().unwrap();
            }
            (p, io)
        })
        .collect()
}

fn run(arm: &mut [(JointPhysics, JointIo)]) {
    for k in 0..STEPS_PER_ITER {
        for (p, io) in arm.iter_mut() {
            // STEP high every 5th tick, low the next: 20 kHz microsteps.
            match k % 5 {
                0 => io.step.set_high().unwrap(),
                1 => io.step.set_low().unwrap(),
                _ => {}
            }
            p.step(DEFAULT_STEP_NS);
        }
    }
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("physics");
    // Throughput in emulated microseconds, so criterion's "elem/s" reads as
    // emulated us per wall second (1e6 elem/s = real time).
    g.throughput(Throughput::Elements(
        STEPS_PER_ITER * DEFAULT_STEP_NS / 1000,
    ));
    g.bench_function("6_joints_10us_step_10ms_emulated", |b| {
        b.iter_batched_ref(arm, |a| run(a), BatchSize::LargeInput)
    });
    g.finish();
}

/// The whole arm with the real cores: 6 joints idle-streaming full-state
/// cycles at 1 kHz (master + joint cores + physics), 10 ms emulated per
/// iteration, as fast as possible, no pty.
#[cfg(feature = "cores")]
fn bench_arm(c: &mut Criterion) {
    use navi_hil::arm::{ArmConfig, Clock, EmulatedArm};
    let mut g = c.benchmark_group("arm");
    g.throughput(Throughput::Elements(10_000));
    g.bench_function("6_joints_real_cores_10ms_emulated", |b| {
        b.iter_batched_ref(
            || {
                let mut arm = EmulatedArm::new(ArmConfig {
                    clock: Clock::AsFastAsPossible,
                    ..ArmConfig::default()
                })
                .expect("arm");
                arm.run_for(Duration::from_millis(5)).expect("discovery");
                arm
            },
            |arm| arm.run_for(Duration::from_millis(10)).expect("runs"),
            BatchSize::LargeInput,
        )
    });
    g.finish();
}

#[cfg(not(feature = "cores"))]
fn bench_arm(_: &mut Criterion) {}

/// Median, min and max of `runs` measurements of emulated seconds per
/// wall second: `setup` once per run (not timed), then `run` emulating
/// `emulated`.
fn speedup<T>(
    runs: usize,
    emulated: Duration,
    mut setup: impl FnMut() -> T,
    mut run: impl FnMut(&mut T),
) -> (f64, f64, f64) {
    let mut x: Vec<f64> = (0..runs)
        .map(|_| {
            let mut state = setup();
            let t0 = Instant::now();
            run(&mut state);
            emulated.as_secs_f64() / t0.elapsed().as_secs_f64()
        })
        .collect();
    x.sort_by(f64::total_cmp);
    (x[x.len() / 2], x[0], x[x.len() - 1])
}

fn print_figure(name: &str, (median, lo, hi): (f64, f64, f64), what: &str) {
    println!(
        "figure {name}: {median:.0}x real time (median of 5 runs of 1 s emulated, range {lo:.0}-{hi:.0}x, one thread; {what})"
    );
}

/// The machine the figures were taken on.
fn print_machine() {
    let cpus = std::thread::available_parallelism().map_or(0, |n| n.get());
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let load = load
        .split_whitespace()
        .take(3)
        .collect::<Vec<_>>()
        .join(" ");
    println!("machine: {cpus} CPUs, load average {load} (wall-clock figures read lower on a loaded machine)");
}

fn figures() {
    const RUNS: usize = 5;
    print_machine();
    let second = Duration::from_secs(1);
    let physics = speedup(RUNS, second, arm, |a| {
        for _ in 0..(second.as_nanos() as u64 / (STEPS_PER_ITER * DEFAULT_STEP_NS)) {
            run(a);
        }
    });
    print_figure(
        "emulator_physics_6_joints_stepping",
        physics,
        "physics only, 10 us step, 20 kHz STEP on every joint",
    );
    #[cfg(feature = "cores")]
    {
        use navi_hil::arm::{ArmConfig, Clock, EmulatedArm, LinkHost};
        use navi_protocol::i2c::JointMode;
        use navi_protocol::link::{HostToMaster, JointSel};
        let config = || ArmConfig {
            clock: Clock::AsFastAsPossible,
            ..ArmConfig::default()
        };
        let idle = speedup(
            RUNS,
            second,
            || {
                let mut arm = EmulatedArm::new(config()).expect("arm");
                arm.run_for(Duration::from_millis(5)).expect("discovery");
                arm
            },
            |arm| arm.run_for(second).expect("runs"),
        );
        print_figure(
            "emulator_whole_arm_idle",
            idle,
            "real cores, 1 kHz full-state cycles, no host",
        );
        let moving = speedup(
            RUNS,
            second,
            || {
                let mut arm = EmulatedArm::new(config()).expect("arm");
                let mut host = LinkHost::new();
                host.handshake(&mut arm).expect("runs").expect("HelloReply");
                host.send(
                    &mut arm,
                    &HostToMaster::SetMode {
                        joint: JointSel::All,
                        mode: JointMode::Active,
                    },
                )
                .expect("sends");
                host.run_ms(&mut arm, 3000).expect("runs");
                let mut targets = heapless::Vec::new();
                for _ in 0..6 {
                    targets.push(5000u16).expect("six");
                }
                host.send(
                    &mut arm,
                    &HostToMaster::Move {
                        move_id: 1,
                        duration_ms: 10_000,
                        targets_counts: targets,
                    },
                )
                .expect("sends");
                host.run_ms(&mut arm, 2000).expect("runs");
                (arm, host)
            },
            |(arm, host)| host.run_ms(arm, 1000).expect("runs"),
        );
        print_figure(
            "emulator_whole_arm_moving",
            moving,
            "real cores, all six joints stepping, host heartbeats and telemetry in process",
        );
    }
    print_machine();
}

criterion_group!(benches, bench, bench_arm);

fn main() {
    figures();
    if std::env::args().any(|a| a == "figures-only") {
        return;
    }
    benches();
    Criterion::default().configure_from_args().final_summary();
}
