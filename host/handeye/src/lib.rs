//! Relating a robot to a tracker: robot-world/hand-eye calibration
//! `A_i X = Y B_i` (separable and simultaneous closed forms of the UR5
//! thesis, then a weighted refinement on SE(3)), classic hand-eye
//! `A_i X = X B_i`, pivot calibration of a tracked pointer, the error metrics
//! and the degeneracy checks that refuse a pose set which cannot determine the
//! unknowns.
#![forbid(unsafe_code)]
