//! CT images for the CT-guided biopsy workflow (chapter 5 of the Navi-Robot
//! thesis): a CT series read from DICOM files or received over the network
//! (C-STORE), held as one [`Volume`] of Hounsfield units on a regular grid whose
//! voxels are placed in DICOM patient coordinates (LPS, mm); the spherical
//! skin markers found in it; and synthetic CT phantoms with their ground truth
//! for tests and trials. Everything here is in DICOM's LPS frame; conversion to
//! Slicer's RAS happens in one named place on the OpenIGTLink side.
#![forbid(unsafe_code)]

pub mod markers;
pub mod phantom;
pub mod volume;

pub use volume::{Volume, VolumeError, VolumeGeometry};
