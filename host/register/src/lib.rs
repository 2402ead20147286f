//! Registration of image space to the robot: paired-point rigid registration
//! (Horn/Umeyama) with automatic correspondence from inter-marker distances,
//! fiducial and predicted target registration error (Fitzpatrick and West),
//! the patient frame Pat_CS from three skin markers, registration strategy II
//! through an optical localizer (thesis eqs. 80-86), and the tracker-input
//! trait that recorded CSV streams and OpenIGTLink clients both feed.
//!
//! Layers, bottom up:
//! - [`rigid`]: the SVD fit with the reflection guard and its refusals
//!   ([`RegistrationError`]), FRE overall and per marker;
//! - [`correspond`]: unordered point sets matched from their distance
//!   matrices (interpretation tree), refused when ambiguous;
//! - [`tre`]: expected FRE and predicted TRE at a target from a stated FLE;
//! - [`frames`]: Pat_CS from 3 skin markers, the marker frame M from 4 spheres;
//! - [`strategy2`]: the transform chain of eqs. 80-86, every transform named
//!   by its frames (`rcs_from_ct` maps CT coordinates to robot coordinates);
//! - [`tracker`]: [`TrackerSource`] (object safe, std only), a recorded CSV
//!   stream and a simulated tracker with a stated noise model;
//! - [`file`]: the registration file `navi register` writes and `navi ct plan`
//!   reads, and the `x_mm,y_mm,z_mm` point CSV.
//!
//! Conventions: lengths in mm, angles in rad; `a_from_b` maps coordinates in
//! frame b to frame a (`p_a = a_from_b * p_b`). For CT registration the fixed
//! set is the robot (RCS) and the moving set is CT (DICOM LPS), so
//! `fixed_from_moving` is `rcs_from_ct`.
//!
//! ```
//! use navi_register::{predicted_tre_mm, register_paired, Point};
//! use nalgebra::{Isometry3, Vector3};
//!
//! let ct = [
//!     Point::new(150.0, -110.0, 0.0),
//!     Point::new(-150.0, -110.0, 10.0),
//!     Point::new(0.0, -90.0, -450.0),
//!     Point::new(40.0, -130.0, -220.0),
//! ];
//! let rcs_from_ct_true = Isometry3::new(Vector3::new(800.0, -200.0, -300.0), Vector3::new(1.5, 0.1, -0.2));
//! let rcs: Vec<Point> = ct.iter().map(|p| rcs_from_ct_true * p).collect();
//! let reg = register_paired(&rcs, &ct)?;
//! let rcs_from_ct = reg.fixed_from_moving;
//! assert!(reg.fre_mm < 1e-9);
//! let target_ct = Point::new(30.0, -20.0, -200.0);
//! assert!((rcs_from_ct * target_ct - rcs_from_ct_true * target_ct).norm() < 1e-9);
//! // With markers localised to 0.5 mm RMS the target error is predicted at:
//! let tre_mm = predicted_tre_mm(&ct, &target_ct, 0.5)?;
//! assert!(tre_mm > 0.25 && tre_mm < 0.5);
//! # Ok::<(), navi_register::RegistrationError>(())
//! ```
#![forbid(unsafe_code)]

pub mod correspond;
pub mod error;
pub mod file;
pub mod frames;
pub mod noise;
pub mod rigid;
pub mod strategy2;
pub mod tracker;
pub mod tre;

pub use correspond::{find_correspondence, register_unordered, Correspondence, MatchOptions};
pub use error::RegistrationError;
pub use file::{read_points_csv, PointsCsvError, RegistrationFile, RegistrationFileError};
pub use frames::{m_from_needle, marker_frame, patient_frame, NEEDLE_IN_M_MM};
pub use rigid::{register_paired, PointRegistration, MIN_SPREAD_RATIO};
pub use strategy2::{
    adj_needle_from_init_needle, marker_geometry_in_m, predicted_target_error_mm, FrameFit,
    MarkerReadings, SimulatedScene, StrategyTwo, StrategyTwoInput, TrackerReading,
};
pub use tracker::{
    mean_of, mean_pose, to_csv, CsvTracker, MeanPose, SimulatedTracker, ToolSample, TrackerError,
    TrackerNoise, TrackerSource, TRACKER_CSV_HEADER,
};
pub use tre::{expected_fre_mm, predicted_tre_mm};

/// A point in mm (re-exported so callers need not name nalgebra's types).
pub type Point = nalgebra::Point3<f64>;
