//! The emulated arm as `navi sim`, `navi demo` and `navi serve` start it:
//! powered up and settled before any client connects.

use std::time::Duration;

use anyhow::Context as _;
use navi_hil::arm::EmulatedArm;

/// Powers the arm up before a client may connect: runs emulated time until
/// the master has discovered its joints (its first ~2 ms of bus work) and
/// every joint has finished its power-up lock cycle (brake, then clutch:
/// 60 ms from locked units, up to ~600 ms from released ones), so the first
/// `status` sees a settled, locked arm. Bounded by [`POWER_UP_LIMIT`]; a
/// joint still in transition then (a faulty brake) is served as it is.
pub fn settle_discovery(arm: &mut EmulatedArm) -> anyhow::Result<()> {
    arm.run_for(DISCOVERY_TIME)
        .context("emulator loop during discovery")?;
    let mut waited = DISCOVERY_TIME;
    while waited < POWER_UP_LIMIT && joints_in_transition(arm) {
        arm.run_for(POWER_UP_STEP)
            .context("emulator loop during power-up")?;
        waited += POWER_UP_STEP;
    }
    Ok(())
}

fn joints_in_transition(arm: &EmulatedArm) -> bool {
    (0..arm.joint_count()).any(|i| {
        arm.joint(i)
            .is_some_and(|j| j.core.0.joint_state() == navi_protocol::i2c::JointState::Transition)
    })
}

/// Emulated time before the pty is offered (discovery takes about 2 ms).
pub const DISCOVERY_TIME: Duration = Duration::from_millis(20);
/// Longest emulated power-up before the pty is offered anyway.
pub const POWER_UP_LIMIT: Duration = Duration::from_secs(3);
/// Granularity of the power-up wait.
const POWER_UP_STEP: Duration = Duration::from_millis(10);

/// One line per joint of the emulated arm's final state (what `navi sim`
/// prints when it stops, so a test can see the brakes locked after the
/// host went away).
pub fn joint_summary(arm: &EmulatedArm) -> Vec<String> {
    (0..arm.joint_count())
        .filter_map(|i| {
            let j = arm.joint(i)?;
            let c = &j.core.0;
            Some(format!(
                "joint {}: state {:?}, brake {:?}, clutch {:?}, fault {:?}",
                i + 1,
                c.joint_state(),
                c.brake_state(navi_protocol::i2c::BrakeUnit::Brake),
                c.brake_state(navi_protocol::i2c::BrakeUnit::Clutch),
                c.fault()
            ))
        })
        .collect()
}
