//! The second robot of the seeds: a UR5 holding an ultrasound probe. Its
//! closed-form inverse kinematics (8 branches), the controller's real
//! interfaces (RTDE on TCP 30004 for state, URScript on TCP 30002 for motion),
//! an emulated UR controller that serves both, and Jacobian velocity
//! servoing with speed, acceleration and deadman limits.
#![forbid(unsafe_code)]
