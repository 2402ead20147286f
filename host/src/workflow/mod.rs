//! Clinical workflows on top of the arm, the kinematics and the image
//! crates: what a person does with the robot, step by step, each step a
//! library function the CLI calls and the tests drive on the emulated arm.
//!
//! - [`ct`]: CT-guided biopsy (thesis chapter 5): the touch probe of
//!   registration strategy I (5.2), and plan and place from CT coordinates
//!   through a CT-to-robot registration (5.4 with targeting, 4.7).

pub mod ct;
pub mod us_servo;
