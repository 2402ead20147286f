//! Physics speed: a 6-joint arm at the 10 us step. Each iteration emulates
//! 10 ms (1000 steps x 6 joints) with every joint moving (STEP pulses at
//! 20 kHz through an engaged clutch) and one brake motor running, so the
//! slow paths are included. Emulated seconds per wall second =
//! 10 ms / reported time per iteration (target >= 10x).
//!
//! The `arm` group does the same for the whole arm with the real cores.
//!
//! Run: `cargo bench -p navi-hil --bench physics`

use criterion::{criterion_group, criterion_main, BatchSize, Criterion, Throughput};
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
    use std::time::Duration;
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

criterion_group!(benches, bench, bench_arm);
criterion_main!(benches);
