//! Frames built from markers: the patient frame Pat_CS from three skin
//! markers and the end-effector marker frame M from its four spheres (spec
//! "Frames"). Both return `space_from_frame` for whatever space the marker
//! coordinates are in (CT, the localizer), so the same construction on the
//! same markers in two spaces relates those spaces.

use crate::error::RegistrationError;
use crate::rigid::{centroid, check_layout, scatter};
use crate::Point;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};

/// Needle tip (NCS origin) in the marker frame M, measured on a CMM (mm).
/// The spec gives only this offset: [`m_from_needle`] takes the NCS axes
/// parallel to M's unless the caller supplies the measured rotation.
pub const NEEDLE_IN_M_MM: [f64; 3] = [-82.52, -11.58, -38.32];

/// The spec's marker-to-needle offset as a transform, NCS axes parallel to M.
pub fn m_from_needle() -> Isometry3<f64> {
    Isometry3::translation(NEEDLE_IN_M_MM[0], NEEDLE_IN_M_MM[1], NEEDLE_IN_M_MM[2])
}

fn frame(origin: Point, x: Vector3<f64>, y: Vector3<f64>, z: Vector3<f64>) -> Isometry3<f64> {
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    Isometry3::from_parts(
        Translation3::from(origin.coords),
        UnitQuaternion::from_rotation_matrix(&r),
    )
}

/// Pat_CS from three skin markers: origin at their centroid, z normal to
/// their plane, y from the origin towards the pelvis marker
/// `markers[pelvis]`, x = y x z. The sign of z is set by the order the
/// markers are given in: z = (m1 - m0) x (m2 - m0) normalised, so give the
/// markers in the same order in every space. Returns `space_from_pat`.
pub fn patient_frame(
    markers: &[Point; 3],
    pelvis: usize,
) -> Result<Isometry3<f64>, RegistrationError> {
    if pelvis > 2 {
        return Err(RegistrationError::BadPelvisIndex { index: pelvis });
    }
    check_layout(markers, "patient marker")?;
    let c = centroid(markers);
    let z = (markers[1] - markers[0])
        .cross(&(markers[2] - markers[0]))
        .normalize();
    let to_pelvis = markers[pelvis] - c;
    // The pelvis marker lies in the markers' plane; removing the z part only
    // guards rounding.
    let y = (to_pelvis - z * z.dot(&to_pelvis)).normalize();
    Ok(frame(c, y.cross(&z), y, z))
}

/// The marker frame M from its 4 sphere centres: origin at their centroid,
/// x normal to their least-squares plane, y towards sphere 0 projected into
/// that plane, z = x x y. The sign of x is set by the order of the spheres:
/// listed around the marker, they run counter-clockwise seen from +x (x along
/// the sum of (s_i - c) x (s_(i+1) - c)). Returns `space_from_m`.
pub fn marker_frame(spheres: &[Point; 4]) -> Result<Isometry3<f64>, RegistrationError> {
    check_layout(spheres, "marker sphere")?;
    let c = centroid(spheres);
    let eig = scatter(spheres).symmetric_eigen();
    let k = eig.eigenvalues.imin();
    let mut x: Vector3<f64> = eig.eigenvectors.column(k).into_owned().normalize();
    let winding: Vector3<f64> = (0..4)
        .map(|i| (spheres[i] - c).cross(&(spheres[(i + 1) % 4] - c)))
        .sum();
    let extent = (0..4).map(|i| (spheres[i] - c).norm_squared()).sum::<f64>();
    // Listed around a square the net winding equals the sum of squared
    // radii; a self-crossing order (a bow tie) has little, and its sign would
    // be set by noise. A quarter still accepts rectangles up to 8:1.
    if winding.dot(&x).abs() < 0.25 * extent {
        return Err(RegistrationError::NoWinding {
            set: "marker sphere",
        });
    }
    if winding.dot(&x) < 0.0 {
        x = -x;
    }
    let to_s0 = spheres[0] - c;
    let y = (to_s0 - x * x.dot(&to_s0)).normalize();
    Ok(frame(c, x, y, x.cross(&y)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pose() -> Isometry3<f64> {
        Isometry3::new(
            Vector3::new(5.0, 60.0, -700.0),
            Vector3::new(1.0, -0.3, 0.6),
        )
    }

    #[test]
    fn patient_frame_axes_follow_the_spec() {
        // Clavicles at (+-150, 0, 0), pelvis at (0, -450, 0), in a frame A.
        let m = [
            Point::new(150.0, 0.0, 0.0),
            Point::new(-150.0, 0.0, 0.0),
            Point::new(0.0, -450.0, 0.0),
        ];
        let a_from_pat = patient_frame(&m, 2).unwrap();
        assert!((a_from_pat.translation.vector - Vector3::new(0.0, -150.0, 0.0)).norm() < 1e-12);
        let r = a_from_pat.rotation.to_rotation_matrix();
        assert!(
            (r * Vector3::y() - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-12,
            "y to the pelvis"
        );
        // (m1 - m0) x (m2 - m0) = (-300,0,0) x (-150,-450,0) = +z.
        assert!((r * Vector3::z() - Vector3::z()).norm() < 1e-12);
        assert!((r.matrix().determinant() - 1.0).abs() < 1e-12);
        // Moving the markers rigidly moves the frame with them.
        let moved = m.map(|p| pose() * p);
        let b_from_pat = patient_frame(&moved, 2).unwrap();
        assert!(
            ((pose() * a_from_pat).to_homogeneous() - b_from_pat.to_homogeneous()).norm() < 1e-9
        );
        assert_eq!(
            patient_frame(&m, 3),
            Err(RegistrationError::BadPelvisIndex { index: 3 })
        );
        let line = [
            Point::origin(),
            Point::new(100.0, 0.0, 0.0),
            Point::new(200.0, 1.0, 0.0),
        ];
        assert!(matches!(
            patient_frame(&line, 0),
            Err(RegistrationError::NearCollinear { .. })
        ));
    }

    #[test]
    fn marker_frame_from_four_spheres() {
        // Spheres in the y-z plane, counter-clockwise seen from +x.
        let s = [
            Point::new(0.0, 50.0, 0.0),
            Point::new(0.0, 0.0, 40.0),
            Point::new(0.0, -30.0, 0.0),
            Point::new(0.0, 0.0, -60.0),
        ];
        let a_from_m = marker_frame(&s).unwrap();
        let c = centroid(&s);
        assert!((a_from_m.translation.vector - c.coords).norm() < 1e-12);
        let r = a_from_m.rotation.to_rotation_matrix();
        assert!((r * Vector3::x() - Vector3::x()).norm() < 1e-12);
        let y = (s[0] - c).normalize();
        assert!((r * Vector3::y() - y).norm() < 1e-12);
        let b_from_m = marker_frame(&s.map(|p| pose() * p)).unwrap();
        assert!(((pose() * a_from_m).to_homogeneous() - b_from_m.to_homogeneous()).norm() < 1e-9);
        // Reversed order flips x.
        let rev = [s[0], s[3], s[2], s[1]];
        let r2 = marker_frame(&rev).unwrap().rotation.to_rotation_matrix();
        assert!((r2 * Vector3::x() + Vector3::x()).norm() < 1e-12);
        // A bow tie order has no winding.
        let bow = [s[0], s[2], s[1], s[3]];
        assert_eq!(
            marker_frame(&bow),
            Err(RegistrationError::NoWinding {
                set: "marker sphere"
            })
        );
    }
}
