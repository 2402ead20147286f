//! Registration of image space to the robot: paired-point rigid registration
//! (Horn/Umeyama) with automatic correspondence from inter-marker distances,
//! fiducial and predicted target registration error (Fitzpatrick and West),
//! the patient frame Pat_CS from three skin markers, registration strategy II
//! through an optical localizer (thesis eqs. 80-86), and the tracker-input
//! trait that recorded CSV streams and OpenIGTLink clients both feed.
#![forbid(unsafe_code)]
