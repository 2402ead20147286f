//! The detector refuses bright objects that are not spheres of the asked
//! diameter (issue 11, section 2): a vessel (tube of the marker's own
//! diameter), the table (slab), a bone-like elongated blob, a sphere of another
//! diameter, a marker cut by the volume's edge; and it still finds the centre
//! of a holed marker (the probe hole of strategy I) and of a marker among them.
//! Each case has a control that passes, so the test can fail.

use nalgebra::Vector3;
use navi_ct::markers::{analyse_markers, find_markers, MarkerParams, Rejection};
use navi_ct::{Volume, VolumeGeometry};

const AIR: f32 = -1000.0;
const TISSUE: f32 = 40.0;
const DENSE: f32 = 900.0;

/// A small painter: a tissue block in air, with solids painted on top
/// (supersampled 3 x 3 x 3 for partial volume), in an axial grid of 1 x 1 x 2 mm.
type Inside = Box<dyn Fn(&Vector3<f64>) -> bool>;

struct Scene {
    dims: [usize; 3],
    spacing: [f64; 3],
    solids: Vec<(Inside, f32)>,
}

impl Scene {
    fn new(dims: [usize; 3]) -> Self {
        Self {
            dims,
            spacing: [1.0, 1.0, 2.0],
            solids: Vec::new(),
        }
    }

    fn add(mut self, hu: f32, inside: impl Fn(&Vector3<f64>) -> bool + 'static) -> Self {
        self.solids.push((Box::new(inside), hu));
        self
    }

    fn sphere(self, c: [f64; 3], d: f64) -> Self {
        let c = Vector3::from(c);
        self.add(DENSE, move |p| (p - c).norm() <= d / 2.0)
    }

    fn volume(&self) -> Volume {
        let [nx, ny, nz] = self.dims;
        let mut hu = vec![0f32; nx * ny * nz];
        let mut state = 7u64;
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let mut sum = 0.0;
                    for (a, b, c) in (0..27).map(|n| (n % 3, (n / 3) % 3, n / 9)) {
                        let p = Vector3::new(
                            (i as f64 + (a as f64 - 1.0) / 3.0) * self.spacing[0],
                            (j as f64 + (b as f64 - 1.0) / 3.0) * self.spacing[1],
                            (k as f64 + (c as f64 - 1.0) / 3.0) * self.spacing[2],
                        );
                        // Tissue fills y >= 20 mm (the "body"); air above it.
                        let base = if p.y >= 20.0 { TISSUE } else { AIR };
                        sum += self
                            .solids
                            .iter()
                            .rev()
                            .find(|(f, _)| f(&p))
                            .map_or(base, |s| s.1);
                    }
                    // A little deterministic noise (uniform, +-15 HU).
                    state = state
                        .wrapping_mul(6364136223846793005)
                        .wrapping_add(1442695040888963407);
                    let noise = ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 30.0;
                    hu[i + nx * (j + ny * k)] = sum / 27.0 + noise;
                }
            }
        }
        let g = VolumeGeometry::axial(Vector3::zeros(), self.spacing);
        Volume::new(self.dims, hu, g, "test").unwrap()
    }
}

fn params() -> MarkerParams {
    MarkerParams::new(12.0)
}

#[test]
fn a_marker_on_the_skin_is_found_at_its_centre() {
    let v = Scene::new([64, 64, 20])
        .sphere([30.3, 15.6, 19.4], 12.0)
        .volume();
    let found = find_markers(&v, &params()).unwrap();
    assert_eq!(found.len(), 1);
    let e = (found[0].center_lps_mm - Vector3::new(30.3, 15.6, 19.4)).norm();
    assert!(e < 0.25, "error {e} mm");
    assert!((found[0].diameter_mm - 12.0).abs() < 0.3);
    assert!(found[0].score > 0.7 && found[0].score <= 1.0);
}

#[test]
fn a_holed_marker_gives_the_sphere_centre_not_the_centroid_of_the_holed_solid() {
    // 0.4 mm above the skin: a sliver of air under the marker, thinner than a voxel.
    let c = Vector3::new(30.3, 13.6, 19.4);
    // A 3 mm cylindrical probe hole, 5 mm deep, opening away from the skin (-y).
    let v = Scene::new([64, 64, 20])
        .sphere(c.into(), 12.0)
        .add(AIR, move |p| {
            let d = p - c;
            d.y <= -1.0 && (d.x * d.x + d.z * d.z).sqrt() <= 1.5
        })
        .volume();
    let found = find_markers(&v, &params()).unwrap();
    assert_eq!(found.len(), 1);
    let e = (found[0].center_lps_mm - c).norm();
    assert!(e < 0.25, "error {e} mm");
    // The holed solid's centroid is 0.13 mm off along the hole axis: the fit
    // must do much better than that.
    assert!(e < 0.05, "error {e} mm");
}

#[test]
fn a_vessel_of_the_marker_diameter_is_refused_along_and_across_the_slices() {
    // Along the slice axis (a circle of the right size in every slice) ...
    let along = Scene::new([64, 64, 20])
        .add(300.0, |p| {
            ((p.x - 30.0).powi(2) + (p.y - 35.0).powi(2)).sqrt() <= 6.0
        })
        .volume();
    let a = analyse_markers(&along, &params()).unwrap();
    assert!(a.markers.is_empty(), "{:?}", a.markers);
    assert!(
        matches!(a.rejected[0].reason, Rejection::TooLong { .. }),
        "{:?}",
        a.rejected
    );
    // ... and tilted 60 degrees from it (elliptic, drifting sections).
    let tilted = Scene::new([64, 64, 20])
        .add(300.0, |p| {
            let axis = Vector3::new(60f64.to_radians().sin(), 0.0, 60f64.to_radians().cos());
            let d = p - Vector3::new(30.0, 35.0, 19.0);
            (d - axis * d.dot(&axis)).norm() <= 6.0
        })
        .volume();
    let t = analyse_markers(&tilted, &params()).unwrap();
    assert!(t.markers.is_empty(), "{:?}", t.markers);
    assert!(!t.rejected.is_empty());
}

#[test]
fn the_table_and_a_bone_are_refused_but_a_marker_beside_them_is_found() {
    let v = Scene::new([80, 64, 20])
        // Table: a 10 mm slab under the body.
        .add(250.0, |p| p.y >= 52.0 && p.y <= 62.0)
        // Bone: an ellipsoid 10 x 14 x 30 mm, tilted.
        .add(700.0, |p| {
            let d = p - Vector3::new(55.0, 38.0, 20.0);
            let (c, s) = (0.4f64.cos(), 0.4f64.sin());
            let (u, w) = (c * d.x + s * d.z, -s * d.x + c * d.z);
            (u / 5.0).powi(2) + (d.y / 7.0).powi(2) + (w / 15.0).powi(2) <= 1.0
        })
        .sphere([20.5, 13.8, 19.0], 12.0)
        .volume();
    let a = analyse_markers(&v, &params()).unwrap();
    assert_eq!(a.markers.len(), 1, "{:?} / {:?}", a.markers, a.rejected);
    assert!((a.markers[0].center_lps_mm - Vector3::new(20.5, 13.8, 19.0)).norm() < 0.25);
    assert_eq!(a.rejected.len(), 2, "{:?}", a.rejected);
    assert!(a.rejected.iter().any(|r| matches!(
        r.reason,
        Rejection::TooWide { .. } | Rejection::CutByVolumeEdge
    )));
}

#[test]
fn a_sphere_of_another_diameter_is_refused_and_found_when_asked_for() {
    let v = Scene::new([64, 64, 20])
        .sphere([30.0, 30.0, 19.0], 9.0)
        .volume();
    let a = analyse_markers(&v, &params()).unwrap();
    assert!(a.markers.is_empty(), "{:?}", a.markers);
    assert!(
        matches!(a.rejected[0].reason, Rejection::SizeMismatch { measured_diameter_mm } if (measured_diameter_mm - 9.0).abs() < 0.5),
        "{:?}",
        a.rejected
    );
    let found = find_markers(&v, &MarkerParams::new(9.0)).unwrap();
    assert_eq!(found.len(), 1);
}

#[test]
fn a_marker_cut_by_the_volume_edge_is_refused_and_listed() {
    // Centre 3 mm inside the first slice's edge: the sphere sticks out.
    let v = Scene::new([64, 64, 20])
        .sphere([30.0, 30.0, 3.0], 12.0)
        .volume();
    let a = analyse_markers(&v, &params()).unwrap();
    assert!(a.markers.is_empty(), "{:?}", a.markers);
    assert_eq!(a.rejected.len(), 1);
    assert_eq!(a.rejected[0].reason, Rejection::CutByVolumeEdge);
    // Cut in-plane (i = 0) as well.
    let v = Scene::new([64, 64, 20])
        .sphere([2.0, 30.0, 19.0], 12.0)
        .volume();
    let a = analyse_markers(&v, &params()).unwrap();
    assert!(a.markers.is_empty());
    assert_eq!(a.rejected[0].reason, Rejection::CutByVolumeEdge);
}
