//! Error prediction for point-based rigid registration (Fitzpatrick, West and
//! Maurer 1998, "Predicting error in rigid-body point-based registration").
//!
//! FLE is the RMS 3D fiducial localisation error (FLE^2 = E|e|^2, so an
//! isotropic per-axis std sigma gives FLE = sqrt(3) sigma), the same for every
//! fiducial; when both sets are noisy, FLE^2 = FLE_fixed^2 + FLE_moving^2.
//! - expected FRE: <FRE^2> = (1 - 2/N) FLE^2;
//! - predicted TRE at a target r: <TRE^2(r)> = FLE^2/N (1 + 1/3 sum_k d_k^2/f_k^2),
//!   with d_k the distance of r from the k-th principal axis of the fiducial
//!   configuration and f_k the RMS distance of the fiducials from that axis.
//!
//! Both are first-order (small FLE against the fiducial spread) RMS values.

use crate::error::RegistrationError;
use crate::rigid::{centroid, check_layout, scatter};
use crate::Point;

fn check_fle(fle_mm: f64) -> Result<(), RegistrationError> {
    if fle_mm.is_finite() && fle_mm >= 0.0 {
        Ok(())
    } else {
        Err(RegistrationError::BadParameter {
            name: "fle_mm",
            value: fle_mm,
        })
    }
}

/// Expected RMS FRE for `n` fiducials with RMS localisation error `fle_mm`.
pub fn expected_fre_mm(n: usize, fle_mm: f64) -> Result<f64, RegistrationError> {
    check_fle(fle_mm)?;
    if n < 3 {
        return Err(RegistrationError::TooFewPoints { got: n, need: 3 });
    }
    Ok(fle_mm * (1.0 - 2.0 / n as f64).sqrt())
}

/// Predicted RMS TRE (mm) at `target`, given the fiducials and the target in
/// the same space (either one: the prediction is invariant under rigid motion).
pub fn predicted_tre_mm(
    fiducials: &[Point],
    target: &Point,
    fle_mm: f64,
) -> Result<f64, RegistrationError> {
    check_fle(fle_mm)?;
    check_layout(fiducials, "fiducial")?;
    if !target.coords.iter().all(|c| c.is_finite()) {
        return Err(RegistrationError::NotFinite {
            set: "target",
            index: 0,
        });
    }
    let n = fiducials.len() as f64;
    let c = centroid(fiducials);
    let eig = scatter(fiducials).symmetric_eigen();
    let r = target - c;
    let mut sum = 0.0;
    for k in 0..3 {
        let axis = eig.eigenvectors.column(k);
        // f_k^2: mean squared distance of the fiducials from axis k.
        let f2 = fiducials
            .iter()
            .map(|p| {
                let v = p - c;
                v.norm_squared() - v.dot(&axis).powi(2)
            })
            .sum::<f64>()
            / n;
        let d2 = r.norm_squared() - r.dot(&axis).powi(2);
        // check_layout refused collinear layouts, so every f_k^2 > 0.
        sum += d2 / f2;
    }
    Ok((fle_mm * fle_mm / n * (1.0 + sum / 3.0)).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::noise::GaussianRng;
    use crate::rigid::register_paired;
    use nalgebra::{Isometry3, Vector3};

    fn fiducials() -> Vec<Point> {
        vec![
            Point::new(-150.0, 0.0, 10.0),
            Point::new(150.0, 10.0, 0.0),
            Point::new(0.0, -420.0, 30.0),
            Point::new(20.0, -200.0, 90.0),
        ]
    }

    /// Monte Carlo: noisy moving fiducials (per-axis sigma), RMS TRE at
    /// targets near and far against the formula.
    #[test]
    fn formula_matches_monte_carlo_tre_and_fre() {
        let fid = fiducials();
        let truth = Isometry3::new(
            Vector3::new(400.0, -80.0, 300.0),
            Vector3::new(0.2, 0.5, -1.3),
        );
        let fixed: Vec<Point> = fid.iter().map(|p| truth * p).collect();
        let sigma = 0.7;
        let fle = 3f64.sqrt() * sigma;
        let targets = [
            Point::new(0.0, -150.0, -80.0),
            Point::new(300.0, 200.0, -250.0),
            Point::new(0.0, -150.0, 30.0),
        ];
        let mut rng = GaussianRng::new(1998);
        let trials = 20_000;
        let mut tre2 = [0.0; 3];
        let mut fre2 = 0.0;
        for _ in 0..trials {
            let noisy: Vec<Point> = fid.iter().map(|p| p + rng.normal3(sigma)).collect();
            let reg = register_paired(&fixed, &noisy).unwrap();
            fre2 += reg.fre_mm * reg.fre_mm;
            for (t, acc) in targets.iter().zip(tre2.iter_mut()) {
                *acc += (reg.fixed_from_moving * t - truth * t).norm_squared();
            }
        }
        for (t, acc) in targets.iter().zip(tre2) {
            let simulated = (acc / trials as f64).sqrt();
            let predicted = predicted_tre_mm(&fid, t, fle).unwrap();
            let rel = (simulated - predicted).abs() / predicted;
            println!(
                "TRE at {t}: simulated {simulated:.4} mm, predicted {predicted:.4} mm ({:+.1} %)",
                100.0 * (simulated / predicted - 1.0)
            );
            assert!(
                rel < 0.03,
                "target {t}: simulated {simulated:.4} predicted {predicted:.4}"
            );
        }
        let fre_sim = (fre2 / trials as f64).sqrt();
        let fre_pred = expected_fre_mm(fid.len(), fle).unwrap();
        println!("FRE: simulated {fre_sim:.4} mm, expected {fre_pred:.4} mm");
        assert!(
            (fre_sim - fre_pred).abs() / fre_pred < 0.03,
            "{fre_sim} vs {fre_pred}"
        );
    }

    #[test]
    fn tre_is_smallest_at_the_centroid_and_grows_with_distance() {
        let fid = fiducials();
        let c = centroid(&fid);
        let at_c = predicted_tre_mm(&fid, &c, 1.0).unwrap();
        assert!(
            (at_c - 1.0 / 2.0).abs() < 1e-12,
            "FLE/sqrt(N) at the centroid"
        );
        let far = predicted_tre_mm(&fid, &(c + Vector3::new(0.0, 0.0, 500.0)), 1.0).unwrap();
        assert!(far > 2.0 * at_c);
        assert!(matches!(
            predicted_tre_mm(&fid, &c, -1.0),
            Err(RegistrationError::BadParameter { .. })
        ));
        assert!(matches!(
            expected_fre_mm(2, 1.0),
            Err(RegistrationError::TooFewPoints { .. })
        ));
    }
}
