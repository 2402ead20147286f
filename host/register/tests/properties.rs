//! Property tests: random rigid transforms, noise and permutations.

use nalgebra::{Isometry3, Vector3};
use navi_register::noise::GaussianRng;
use navi_register::rigid::check_layout;
use navi_register::{find_correspondence, register_paired, MatchOptions, Point, MIN_SPREAD_RATIO};
use proptest::prelude::*;

fn pose_strategy() -> impl Strategy<Value = Isometry3<f64>> {
    (
        prop::array::uniform3(-1000.0..1000.0f64),
        prop::array::uniform3(-3.0..3.0f64),
    )
        .prop_map(|(t, r)| Isometry3::new(Vector3::from(t), Vector3::from(r)))
}

/// A random layout of `n` markers in a 300 mm box (kept only if well spread,
/// with a margin over the collinearity refusal so the tests' noise cannot
/// push it below, and, up to 4 markers, with inter-marker distances at
/// least 4 mm apart).
fn layout(seed: u64, n: usize) -> Vec<Point> {
    let mut rng = GaussianRng::new(seed);
    loop {
        let p: Vec<Point> = (0..n)
            .map(|_| {
                Point::new(
                    300.0 * rng.uniform() - 150.0,
                    300.0 * rng.uniform() - 150.0,
                    300.0 * rng.uniform() - 150.0,
                )
            })
            .collect();
        let mut d: Vec<f64> = Vec::new();
        for i in 0..n {
            for j in i + 1..n {
                d.push((p[i] - p[j]).norm());
            }
        }
        d.sort_by(f64::total_cmp);
        // Small layouts could be near-isosceles (two assignments within the
        // 2 mm tolerance); from 5 markers a near-symmetry is vanishingly rare.
        let distinct = d[0] > 30.0 && (n > 4 || d.windows(2).all(|w| w[1] - w[0] > 4.0));
        // 2x the refusal's ratio: 0.2-0.5 mm of noise on a layout just
        // above 0.05 could make it near-collinear (a CI seed found one).
        let spread =
            check_layout(&p, "layout").is_ok_and(|s| s[1] / s[0] >= 2.0 * MIN_SPREAD_RATIO);
        if distinct && spread {
            return p;
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn paired_fit_recovers_random_transforms(pose in pose_strategy(), seed in any::<u64>(), n in 3usize..9) {
        let moving = layout(seed, n);
        let fixed: Vec<Point> = moving.iter().map(|p| pose * p).collect();
        let reg = register_paired(&fixed, &moving).unwrap();
        let err = (reg.fixed_from_moving.to_homogeneous() - pose.to_homogeneous()).abs().max();
        prop_assert!(err < 1e-8, "exact data: {}", err);
        prop_assert!(reg.fre_mm < 1e-8);
        let det = reg.fixed_from_moving.rotation.to_rotation_matrix().matrix().determinant();
        prop_assert!((det - 1.0).abs() < 1e-12);
    }

    #[test]
    fn paired_fit_with_noise_stays_near_truth(pose in pose_strategy(), seed in any::<u64>(), n in 4usize..9) {
        let moving = layout(seed, n);
        let mut rng = GaussianRng::new(seed ^ 1);
        let sigma = 0.5;
        let fixed: Vec<Point> = moving.iter().map(|p| pose * p + rng.normal3(sigma)).collect();
        let reg = register_paired(&fixed, &moving).unwrap();
        // The fit is least squares: never worse than the true transform.
        let true_rss: f64 = fixed.iter().zip(&moving).map(|(f, m)| (f - pose * m).norm_squared()).sum();
        let fit_rss: f64 = reg.fre_per_marker_mm.iter().map(|e| e * e).sum();
        prop_assert!(fit_rss <= true_rss + 1e-9);
        // Centroid error is bounded by the (at most 6 sigma) noise.
        let c = moving.iter().map(|p| p.coords).sum::<Vector3<f64>>() / n as f64;
        let at_c = (reg.fixed_from_moving * Point::from(c) - pose * Point::from(c)).norm();
        prop_assert!(at_c < 6.0 * sigma, "{}", at_c);
    }

    #[test]
    fn random_permutations_are_recovered(
        pose in pose_strategy(),
        seed in any::<u64>(),
        n in 3usize..8,
        perm_seed in any::<u64>(),
        extra in 0usize..3,
    ) {
        let moving = layout(seed, n);
        // Shuffle (Fisher-Yates) and add stray points far from the layout.
        let mut order: Vec<usize> = (0..n).collect();
        let mut rng = GaussianRng::new(perm_seed);
        for i in (1..n).rev() {
            let j = (rng.uniform() * (i + 1) as f64) as usize;
            order.swap(i, j);
        }
        let mut fixed: Vec<Point> = order.iter().map(|&j| pose * moving[j] + rng.normal3(0.2)).collect();
        for k in 0..extra {
            fixed.push(pose * Point::new(1000.0 + 300.0 * k as f64, -900.0, 700.0 * k as f64));
        }
        let c = find_correspondence(&fixed, &moving, &MatchOptions::default()).unwrap();
        let expected: Vec<(usize, usize)> = order.iter().copied().enumerate().collect();
        prop_assert_eq!(c.registration.pairs, expected);
        prop_assert_eq!(c.unmatched_fixed, (n..n + extra).collect::<Vec<_>>());
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(512))]

    /// Bad bytes give an error, never a panic: the point CSV, the tracker
    /// CSV (behind each header, so the row parsers are reached) and the
    /// registration file.
    #[test]
    fn parsers_never_panic(body in "[0-9a-zA-Z,.+\\-\\n ]{0,200}") {
        let _ = navi_register::read_points_csv(&body);
        let _ = navi_register::read_points_csv(&format!("x_mm,y_mm,z_mm\n{body}"));
        let _ = navi_register::CsvTracker::parse(&format!("{}\n{body}", navi_register::TRACKER_CSV_HEADER));
        let _ = navi_register::RegistrationFile::from_json(&body);
    }

    /// Any finite point lists: registration and matching answer or refuse.
    #[test]
    fn registration_never_panics(
        f in prop::collection::vec(prop::array::uniform3(-1e3..1e3f64), 0..7),
        m in prop::collection::vec(prop::array::uniform3(-1e3..1e3f64), 0..7),
    ) {
        let f: Vec<Point> = f.into_iter().map(|c| Point::new(c[0], c[1], c[2])).collect();
        let m: Vec<Point> = m.into_iter().map(|c| Point::new(c[0], c[1], c[2])).collect();
        let _ = register_paired(&f, &m);
        let _ = find_correspondence(&f, &m, &MatchOptions::default());
    }
}
