//! The emulated arm: joint physics + joint cores on the emulated bus + the
//! master core + the pty bridge. [`ArmEngine`] is the loop over any cores
//! implementing [`JointCore`] / [`MasterCore`]; [`EmulatedArm`] is the one
//! with the real firmware cores (feature `cores`, on by default).

mod engine;
mod spec;
#[cfg(feature = "cores")]
mod real;

pub use engine::{
    ArmConfig, ArmEngine, ArmError, ArmFaults, ArmOutcome, Clock, JointCore, JointNode, MasterCore,
    Periods, PtyHandle, RunningArm,
};
pub use spec::{FaultSpecError, FAULT_SPEC_HELP};
#[cfg(feature = "cores")]
pub use real::{
    joint_encoder_frame, Bridge, EmuJointController, EmulatedArm, RealJoint, RealMaster, Sense,
    EMULATOR_BUILD_ID, JOINT_POLARITY,
};

#[cfg(all(test, feature = "cores"))]
mod real_tests;
#[cfg(test)]
mod tests;
