//! Correspondence between unordered marker sets from their inter-marker
//! distances (an interpretation tree), then the rigid fit of [`crate::rigid`].
//!
//! The sets may differ in count: every point of the *smaller* set must find a
//! partner in the larger one, and the larger set's extra points (a stray
//! blob in CT, a marker the localizer also sees) are left out and reported.
//! A candidate assignment must keep every pairwise distance within
//! `tolerance_mm`, and its rigid fit must leave every marker within
//! `tolerance_mm` (distances alone cannot tell a 3D layout from its mirror
//! image). Exactly one candidate must survive: two or more (a near-symmetric
//! layout: isosceles triangle, rectangle, square) refuse with
//! [`RegistrationError::Ambiguous`], none with
//! [`RegistrationError::NoCorrespondence`].

use crate::error::RegistrationError;
use crate::rigid::{check_layout, fit_pairs, PointRegistration};
use crate::Point;

/// Most points per set the search takes.
pub const MAX_UNORDERED_POINTS: usize = 32;

/// Options of the correspondence search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatchOptions {
    /// Largest accepted difference between corresponding inter-marker
    /// distances, and largest accepted per-marker residual of the fit (mm).
    /// It should exceed about 3 * sqrt(2) * the per-axis localisation error of
    /// the two sets combined, and stay below the smallest difference between
    /// the layout's distances (else the layout is reported ambiguous).
    pub tolerance_mm: f64,
    /// Node budget of the search (tree nodes visited).
    pub max_nodes: usize,
}

impl Default for MatchOptions {
    fn default() -> Self {
        MatchOptions {
            tolerance_mm: 2.0,
            max_nodes: 1_000_000,
        }
    }
}

/// An unordered registration.
#[derive(Debug, Clone, PartialEq)]
pub struct Correspondence {
    /// The fit over the matched pairs; `registration.pairs` is (fixed index,
    /// moving index), sorted by fixed index.
    pub registration: PointRegistration,
    /// Fixed points with no partner (when the fixed set is the larger one).
    pub unmatched_fixed: Vec<usize>,
    /// Moving points with no partner (when the moving set is the larger one).
    pub unmatched_moving: Vec<usize>,
}

fn dist(points: &[Point]) -> Vec<Vec<f64>> {
    points
        .iter()
        .map(|a| points.iter().map(|b| (a - b).norm()).collect())
        .collect()
}

/// Every distance-consistent injective assignment `small[k] -> large[a[k]]`.
fn search(
    ds: &[Vec<f64>],
    dl: &[Vec<f64>],
    tol: f64,
    max_nodes: usize,
) -> Result<Vec<Vec<usize>>, RegistrationError> {
    let n = ds.len();
    let mut found = Vec::new();
    let mut assign: Vec<usize> = Vec::with_capacity(n);
    let mut used = vec![false; dl.len()];
    let mut nodes = 0usize;
    // Explicit stack of "next candidate to try at depth k".
    let mut next = vec![0usize; n + 1];
    loop {
        let k = assign.len();
        if k == n {
            found.push(assign.clone());
            // Backtrack.
            let Some(last) = assign.pop() else { break };
            used[last] = false;
            continue;
        }
        let mut advanced = false;
        while next[k] < dl.len() {
            let j = next[k];
            next[k] += 1;
            if used[j] {
                continue;
            }
            nodes += 1;
            if nodes > max_nodes {
                return Err(RegistrationError::SearchTooLarge { nodes: max_nodes });
            }
            if assign
                .iter()
                .enumerate()
                .all(|(p, &jp)| (ds[k][p] - dl[j][jp]).abs() <= tol)
            {
                assign.push(j);
                used[j] = true;
                next[k + 1] = 0;
                advanced = true;
                break;
            }
        }
        if !advanced {
            let Some(last) = assign.pop() else { break };
            used[last] = false;
        }
    }
    Ok(found)
}

/// Finds the one assignment between unordered `fixed` and `moving` sets and
/// registers them (see the module doc for the rules and refusals).
pub fn find_correspondence(
    fixed: &[Point],
    moving: &[Point],
    options: &MatchOptions,
) -> Result<Correspondence, RegistrationError> {
    let tol = options.tolerance_mm;
    if !tol.is_finite() || tol < 0.0 {
        return Err(RegistrationError::BadParameter {
            name: "tolerance_mm",
            value: tol,
        });
    }
    for (set, len) in [("fixed", fixed.len()), ("moving", moving.len())] {
        let _ = set;
        if len > MAX_UNORDERED_POINTS {
            return Err(RegistrationError::TooManyPoints {
                got: len,
                max: MAX_UNORDERED_POINTS,
            });
        }
    }
    let moving_is_small = moving.len() <= fixed.len();
    let (small, large) = if moving_is_small {
        (moving, fixed)
    } else {
        (fixed, moving)
    };
    // The layout that is registered is the smaller set and its match in the
    // larger one (same distances, so the same shape): the larger set as a
    // whole is not checked, or a stray point far away (another blob in the
    // CT, a second tool) would make a good layout look collinear.
    let (small_name, large_name) = if moving_is_small {
        ("moving", "fixed")
    } else {
        ("fixed", "moving")
    };
    check_layout(small, small_name)?;
    if let Some(index) = large
        .iter()
        .position(|p| !p.coords.iter().all(|c| c.is_finite()))
    {
        return Err(RegistrationError::NotFinite {
            set: large_name,
            index,
        });
    }
    let found = search(&dist(small), &dist(large), tol, options.max_nodes)?;
    let mut fits: Vec<PointRegistration> = found
        .into_iter()
        .map(|a| {
            let mut pairs: Vec<(usize, usize)> = a
                .iter()
                .enumerate()
                .map(|(k, &j)| if moving_is_small { (j, k) } else { (k, j) })
                .collect();
            pairs.sort_unstable();
            fit_pairs(fixed, moving, pairs)
        })
        .filter(|r| r.fre_per_marker_mm.iter().all(|&e| e <= tol))
        .collect();
    fits.sort_by(|a, b| a.fre_mm.total_cmp(&b.fre_mm));
    match fits.len() {
        0 => Err(RegistrationError::NoCorrespondence {
            tolerance_mm: tol,
            smaller: small.len(),
            larger: large.len(),
        }),
        1 => {
            let registration = fits.remove(0);
            let unmatched_fixed = (0..fixed.len())
                .filter(|i| !registration.pairs.iter().any(|p| p.0 == *i))
                .collect();
            let unmatched_moving = (0..moving.len())
                .filter(|j| !registration.pairs.iter().any(|p| p.1 == *j))
                .collect();
            Ok(Correspondence {
                registration,
                unmatched_fixed,
                unmatched_moving,
            })
        }
        n => Err(RegistrationError::Ambiguous {
            candidates: n,
            best_fre_mm: fits[0].fre_mm,
            second_fre_mm: fits[1].fre_mm,
            tolerance_mm: tol,
        }),
    }
}

/// [`find_correspondence`] returning only the registration.
pub fn register_unordered(
    fixed: &[Point],
    moving: &[Point],
    options: &MatchOptions,
) -> Result<PointRegistration, RegistrationError> {
    find_correspondence(fixed, moving, options).map(|c| c.registration)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Vector3};

    fn pose() -> Isometry3<f64> {
        Isometry3::new(
            Vector3::new(-30.0, 500.0, 12.0),
            Vector3::new(-0.4, 0.9, 0.2),
        )
    }

    fn scalene() -> Vec<Point> {
        vec![
            Point::new(0.0, 0.0, 0.0),
            Point::new(140.0, 0.0, 0.0),
            Point::new(35.0, 260.0, 0.0),
            Point::new(90.0, 110.0, 45.0),
            Point::new(-60.0, 150.0, 20.0),
        ]
    }

    #[test]
    fn shuffled_points_are_matched() {
        let moving = scalene();
        let perm = [3, 0, 4, 2, 1];
        let fixed: Vec<Point> = perm.iter().map(|&j| pose() * moving[j]).collect();
        let c = find_correspondence(&fixed, &moving, &MatchOptions::default()).unwrap();
        let expected: Vec<(usize, usize)> = perm.iter().copied().enumerate().collect();
        assert_eq!(c.registration.pairs, expected);
        assert!(c.registration.fre_mm < 1e-9);
        assert!(c.unmatched_fixed.is_empty() && c.unmatched_moving.is_empty());
    }

    #[test]
    fn extra_points_in_either_set_are_left_out() {
        let moving = scalene();
        let mut fixed: Vec<Point> = moving[..4].iter().map(|p| pose() * p).collect();
        fixed.insert(1, Point::new(900.0, 900.0, 900.0));
        let c = find_correspondence(&fixed, &moving[..4], &MatchOptions::default()).unwrap();
        assert_eq!(c.unmatched_fixed, vec![1]);
        assert_eq!(c.registration.pairs, vec![(0, 0), (2, 1), (3, 2), (4, 3)]);
        let c2 = find_correspondence(&fixed[2..], &moving, &MatchOptions::default()).unwrap();
        assert_eq!(c2.unmatched_moving, vec![0, 4]);
        assert_eq!(c2.registration.pairs, vec![(0, 1), (1, 2), (2, 3)]);
    }

    #[test]
    fn symmetric_layouts_are_refused() {
        // Isosceles within 0.5 mm: two assignments fit within 2 mm.
        let moving = vec![
            Point::new(-100.0, 0.0, 0.0),
            Point::new(100.5, 0.0, 0.0),
            Point::new(0.0, 300.0, 0.0),
        ];
        let fixed: Vec<Point> = moving.iter().map(|p| pose() * p).collect();
        match find_correspondence(&fixed, &moving, &MatchOptions::default()) {
            Err(RegistrationError::Ambiguous { candidates, .. }) => assert_eq!(candidates, 2),
            other => panic!("expected Ambiguous, got {other:?}"),
        }
        // With a tolerance below the asymmetry it is unique again.
        let tight = MatchOptions {
            tolerance_mm: 0.1,
            ..MatchOptions::default()
        };
        assert!(find_correspondence(&fixed, &moving, &tight).is_ok());
        // A square: 8 symmetries, all proper rotations in 3D.
        let sq: Vec<Point> = [(0.0, 0.0), (100.0, 0.0), (100.0, 100.0), (0.0, 100.0)]
            .iter()
            .map(|&(x, y)| Point::new(x, y, 0.0))
            .collect();
        let sqf: Vec<Point> = sq.iter().map(|p| pose() * p).collect();
        match find_correspondence(&sqf, &sq, &MatchOptions::default()) {
            Err(RegistrationError::Ambiguous { candidates, .. }) => assert_eq!(candidates, 8),
            other => panic!("expected Ambiguous, got {other:?}"),
        }
    }

    #[test]
    fn mirror_image_is_not_a_match() {
        // Same distance matrix, but a 3D mirror image: no rotation fits it.
        let moving = scalene();
        let fixed: Vec<Point> = moving.iter().map(|p| Point::new(p.x, p.y, -p.z)).collect();
        let fixed: Vec<Point> = fixed.iter().map(|p| pose() * p).collect();
        assert!(matches!(
            find_correspondence(&fixed, &moving, &MatchOptions::default()),
            Err(RegistrationError::NoCorrespondence { .. })
        ));
    }

    #[test]
    fn unrelated_sets_and_bad_options_are_refused() {
        let moving = scalene();
        let fixed: Vec<Point> = moving
            .iter()
            .map(|p| Point::new(p.x * 1.2, p.y, p.z))
            .collect();
        assert!(matches!(
            find_correspondence(&fixed, &moving, &MatchOptions::default()),
            Err(RegistrationError::NoCorrespondence { .. })
        ));
        let bad = MatchOptions {
            tolerance_mm: f64::NAN,
            ..MatchOptions::default()
        };
        assert!(matches!(
            find_correspondence(&moving, &moving, &bad),
            Err(RegistrationError::BadParameter { .. })
        ));
        let many = vec![Point::new(0.0, 0.0, 0.0); 40];
        assert!(matches!(
            find_correspondence(&many, &moving, &MatchOptions::default()),
            Err(RegistrationError::TooManyPoints { got: 40, .. })
        ));
    }

    #[test]
    fn node_budget_is_enforced() {
        // A 4x4 grid: many equal distances, tiny budget.
        let grid: Vec<Point> = (0..16)
            .map(|k| Point::new((k % 4) as f64 * 50.0, (k / 4) as f64 * 50.0, 0.0))
            .collect();
        let opts = MatchOptions {
            max_nodes: 100,
            ..MatchOptions::default()
        };
        assert_eq!(
            find_correspondence(&grid, &grid, &opts),
            Err(RegistrationError::SearchTooLarge { nodes: 100 })
        );
    }
}
