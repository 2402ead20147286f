//! Clinical workflows on top of the arm, the kinematics and the image
//! crates: what a person does with the robot, step by step, each step a
//! library function the CLI calls and the tests drive on the emulated arm.
//!
//! - [`ct`]: CT-guided biopsy (thesis chapter 5): the touch probe of
//!   registration strategy I (5.2), and plan and place from CT coordinates
//!   through a CT-to-robot registration (5.4 with targeting, 4.7).
//! - [`ct_trial`]: the thesis's Table 7 trials, chapter 5 end to end many
//!   times on the in-process emulated arm ([`emulated_run`]).

pub mod ct;
pub mod ct_trial;
pub mod emulated_run;
pub mod us_servo;
