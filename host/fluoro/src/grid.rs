//! Finding and ordering the circle grid among the detected blobs.
//!
//! The grid is grown from the blob nearest the middle of the detections: its
//! nearest neighbour gives one lattice step, the most perpendicular of the
//! next neighbours the other; each accepted blob predicts its four
//! neighbours from the steps measured on the way to it (this follows
//! perspective and distortion), a prediction is accepted within 35 % of a
//! step. The result must be a complete `COLS x ROWS` rectangle.
//!
//! Orientation (the 180-degree ambiguity of a symmetric grid): the board
//! frame is right-handed with `z` away from the camera (the printed side is
//! seen), so in the image board `x` turns clockwise onto board `y`; of the
//! labellings left, the one whose board `x` axis points most nearly along
//! the image `+u` (rightwards) is taken: the origin circle is then on the
//! left, the first row towards the top, like OpenCV's usual output. When
//! the two best candidates are within 30 degrees of each other (a board
//! turned by about 90 degrees, its `x` axis within 15 degrees of the image
//! vertical, or 45 degrees for a square grid) the image is refused as
//! ambiguous: take it with the board less rotated.

use crate::board::Pattern;
use crate::circles::Blob;
use std::fmt;

/// Why no grid was found in an image.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum GridError {
    /// Fewer circle-like blobs than the pattern has circles.
    TooFewBlobs { found: usize, expected: usize },
    /// The grown grid does not have the pattern's size.
    WrongSize {
        found: [usize; 2],
        expected: [usize; 2],
    },
    /// Two blobs claim the same grid node, or one blob two nodes.
    Inconsistent,
    /// The board orientation cannot be told (see the module doc).
    Ambiguous { x_axis_from_u_deg: f64 },
}

impl fmt::Display for GridError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GridError::TooFewBlobs { found, expected } => write!(
                f,
                "board not found: {found} circle-like blobs, the pattern has {expected} (is the \
                 whole board in view, lit evenly, and --pattern right?)"
            ),
            GridError::WrongSize { found, expected } => write!(
                f,
                "board not found: the circle grid seen is {}x{}, --pattern says {}x{} (is the whole \
                 board in view and --pattern right?)",
                found[0], found[1], expected[0], expected[1]
            ),
            GridError::Inconsistent => write!(
                f,
                "board not found: the circles do not form a regular grid (too oblique or blurred?)"
            ),
            GridError::Ambiguous { x_axis_from_u_deg } => write!(
                f,
                "board orientation ambiguous: its x axis is {x_axis_from_u_deg:.0} deg from the \
                 image's horizontal, a symmetric grid cannot tell its origin corner; take the image \
                 with the board's columns within 75 deg of horizontal"
            ),
        }
    }
}

impl std::error::Error for GridError {}

fn sub(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] - b[0], a[1] - b[1]]
}
fn add(a: [f64; 2], b: [f64; 2]) -> [f64; 2] {
    [a[0] + b[0], a[1] + b[1]]
}
fn neg(a: [f64; 2]) -> [f64; 2] {
    [-a[0], -a[1]]
}
fn norm(a: [f64; 2]) -> f64 {
    a[0].hypot(a[1])
}

/// Finds the pattern's grid; returns the blob centres in board order
/// (`k = col + cols * row`).
pub fn find_grid(blobs: &[Blob], pattern: &Pattern) -> Result<Vec<[f64; 2]>, GridError> {
    let expected = pattern.len();
    let too_few = |found| GridError::TooFewBlobs { found, expected };
    if blobs.len() < expected {
        return Err(too_few(blobs.len()));
    }
    // Keep blobs of the dominant size.
    let mut areas: Vec<f64> = blobs.iter().map(|b| b.area_px).collect();
    areas.sort_by(f64::total_cmp);
    let median = areas[areas.len() / 2];
    let pts: Vec<[f64; 2]> = blobs
        .iter()
        .filter(|b| b.area_px > 0.2 * median && b.area_px < 5.0 * median)
        .map(|b| b.centre_px)
        .collect();
    if pts.len() < expected {
        return Err(too_few(pts.len()));
    }
    let n = pts.len();
    let mean = pts.iter().fold([0.0, 0.0], |a, p| add(a, *p));
    let mean = [mean[0] / n as f64, mean[1] / n as f64];
    let seed = (0..n)
        .min_by(|&a, &b| norm(sub(pts[a], mean)).total_cmp(&norm(sub(pts[b], mean))))
        .ok_or(GridError::Inconsistent)?;
    let mut by_dist: Vec<usize> = (0..n).filter(|&i| i != seed).collect();
    by_dist.sort_by(|&a, &b| norm(sub(pts[a], pts[seed])).total_cmp(&norm(sub(pts[b], pts[seed]))));
    let a = sub(pts[by_dist[0]], pts[seed]);
    let la = norm(a);
    let b = by_dist
        .iter()
        .take(8)
        .map(|&i| sub(pts[i], pts[seed]))
        .filter(|d| norm(*d) < 1.8 * la)
        .min_by(|d, e| {
            let cd = (d[0] * a[0] + d[1] * a[1]).abs() / (norm(*d) * la);
            let ce = (e[0] * a[0] + e[1] * a[1]).abs() / (norm(*e) * la);
            cd.total_cmp(&ce)
        })
        .ok_or(GridError::Inconsistent)?;
    let cos_ab = (a[0] * b[0] + a[1] * b[1]).abs() / (la * norm(b));
    if cos_ab > 0.7 {
        return Err(GridError::Inconsistent);
    }

    // Grow: node -> (i, j), with the steps along +i and +j measured there.
    let mut node_of: Vec<Option<(i64, i64)>> = vec![None; n];
    let mut steps: Vec<([f64; 2], [f64; 2])> = vec![([0.0; 2], [0.0; 2]); n];
    let mut at = std::collections::HashMap::new();
    node_of[seed] = Some((0, 0));
    steps[seed] = (a, b);
    at.insert((0i64, 0i64), seed);
    let mut queue = std::collections::VecDeque::from([seed]);
    while let Some(p) = queue.pop_front() {
        let (i, j) = node_of[p].ok_or(GridError::Inconsistent)?;
        let (sa, sb) = steps[p];
        for (di, dj, step) in [(1, 0, sa), (-1, 0, neg(sa)), (0, 1, sb), (0, -1, neg(sb))] {
            let key = (i + di, j + dj);
            let pred = add(pts[p], step);
            let tol = 0.35 * norm(step);
            let hit = (0..n)
                .filter(|&q| norm(sub(pts[q], pred)) < tol)
                .min_by(|&q, &r| norm(sub(pts[q], pred)).total_cmp(&norm(sub(pts[r], pred))));
            let Some(q) = hit else { continue };
            match (at.get(&key), node_of[q]) {
                (Some(&existing), _) if existing != q => return Err(GridError::Inconsistent),
                (Some(_), _) => {}
                (None, Some(_)) => return Err(GridError::Inconsistent),
                (None, None) => {
                    let measured = sub(pts[q], pts[p]);
                    let (na, nb) = if di != 0 {
                        (if di > 0 { measured } else { neg(measured) }, sb)
                    } else {
                        (sa, if dj > 0 { measured } else { neg(measured) })
                    };
                    node_of[q] = Some(key);
                    steps[q] = (na, nb);
                    at.insert(key, q);
                    queue.push_back(q);
                }
            }
        }
    }
    let i_min = at.keys().map(|k| k.0).min().unwrap_or(0);
    let i_max = at.keys().map(|k| k.0).max().unwrap_or(0);
    let j_min = at.keys().map(|k| k.1).min().unwrap_or(0);
    let j_max = at.keys().map(|k| k.1).max().unwrap_or(0);
    let ni = (i_max - i_min + 1) as usize;
    let nj = (j_max - j_min + 1) as usize;
    let sorted_found = [ni.max(nj), ni.min(nj)];
    let sorted_want = [
        pattern.cols.max(pattern.rows),
        pattern.cols.min(pattern.rows),
    ];
    if sorted_found != sorted_want || at.len() != ni * nj {
        // Reported in the pattern's order (long side first if its is).
        let found = if (pattern.cols >= pattern.rows) == (ni >= nj) {
            [ni, nj]
        } else {
            [nj, ni]
        };
        return Err(GridError::WrongSize {
            found,
            expected: [pattern.cols, pattern.rows],
        });
    }
    let grid = |i: usize, j: usize| pts[at[&(i as i64 + i_min, j as i64 + j_min)]];

    // Candidate labellings: board (col, row) -> grid (i, j).
    type Map = Box<dyn Fn(usize, usize) -> (usize, usize)>;
    let (c, r) = (pattern.cols, pattern.rows);
    let mut cands: Vec<Map> = Vec::new();
    if ni == c && nj == r {
        cands.push(Box::new(|x, y| (x, y)));
        cands.push(Box::new(move |x, y| (c - 1 - x, y)));
        cands.push(Box::new(move |x, y| (x, r - 1 - y)));
        cands.push(Box::new(move |x, y| (c - 1 - x, r - 1 - y)));
    }
    if ni == r && nj == c {
        cands.push(Box::new(|x, y| (y, x)));
        cands.push(Box::new(move |x, y| (r - 1 - y, x)));
        cands.push(Box::new(move |x, y| (y, c - 1 - x)));
        cands.push(Box::new(move |x, y| (r - 1 - y, c - 1 - x)));
    }
    // (angle of board x from +u, labelling) for the right-handed ones.
    let mut scored: Vec<(f64, &Map)> = Vec::new();
    for m in &cands {
        let at_board = |x, y| {
            let (i, j) = m(x, y);
            grid(i, j)
        };
        let xdir = sub(at_board(c - 1, 0), at_board(0, 0));
        let xdir = add(xdir, sub(at_board(c - 1, r - 1), at_board(0, r - 1)));
        let ydir = sub(at_board(0, r - 1), at_board(0, 0));
        let ydir = add(ydir, sub(at_board(c - 1, r - 1), at_board(c - 1, 0)));
        let cross = xdir[0] * ydir[1] - xdir[1] * ydir[0];
        if cross <= 0.0 {
            continue;
        }
        let angle = xdir[1].atan2(xdir[0]).abs().to_degrees();
        scored.push((angle, m));
    }
    scored.sort_by(|p, q| p.0.total_cmp(&q.0));
    let Some(&(best, map)) = scored.first() else {
        return Err(GridError::Inconsistent);
    };
    if scored.len() > 1 && scored[1].0 - best < 30.0 {
        return Err(GridError::Ambiguous {
            x_axis_from_u_deg: best,
        });
    }
    Ok((0..pattern.len())
        .map(|k| {
            let (i, j) = map(k % c, k / c);
            grid(i, j)
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blobs_of(pts: &[[f64; 2]]) -> Vec<Blob> {
        pts.iter()
            .map(|&p| Blob {
                centre_px: p,
                area_px: 50.0,
                elongation: 1.0,
            })
            .collect()
    }

    fn grid_pts(cols: usize, rows: usize, angle_deg: f64) -> Vec<[f64; 2]> {
        let (s, c) = angle_deg.to_radians().sin_cos();
        let mut v = Vec::new();
        for y in 0..rows {
            for x in 0..cols {
                let (bx, by) = (x as f64 * 20.0 - 50.0, y as f64 * 20.0 - 35.0);
                v.push([300.0 + c * bx - s * by, 200.0 + s * bx + c * by]);
            }
        }
        v
    }

    #[test]
    fn orders_a_rotated_grid_with_origin_top_left() {
        let pattern = Pattern {
            cols: 6,
            rows: 4,
            pitch_mm: 10.0,
        };
        for angle in [0.0, 20.0, -40.0, 180.0, 160.0] {
            let truth = grid_pts(6, 4, angle);
            let mut shuffled = truth.clone();
            shuffled.reverse();
            shuffled.swap(3, 17);
            let found = find_grid(&blobs_of(&shuffled), &pattern).unwrap();
            // 180 degrees is the same board seen with the other corner as origin.
            let want: Vec<[f64; 2]> = if angle > 90.0 {
                truth.iter().rev().copied().collect()
            } else {
                truth
            };
            assert_eq!(found, want, "angle {angle}");
        }
    }

    #[test]
    fn refuses_wrong_size_and_ambiguous_orientation() {
        let pattern = Pattern {
            cols: 6,
            rows: 4,
            pitch_mm: 10.0,
        };
        let mut pts = grid_pts(6, 4, 0.0);
        pts.pop();
        pts.push([900.0, 900.0]);
        assert!(matches!(
            find_grid(&blobs_of(&pts), &pattern),
            Err(GridError::WrongSize { .. })
        ));
        assert!(matches!(
            find_grid(&blobs_of(&grid_pts(7, 4, 0.0)), &pattern),
            Err(GridError::WrongSize { .. })
        ));
        assert!(matches!(
            find_grid(&blobs_of(&grid_pts(6, 4, 0.0)[..10]), &pattern),
            Err(GridError::TooFewBlobs {
                found: 10,
                expected: 24
            })
        ));
        let e = find_grid(&blobs_of(&grid_pts(6, 4, 85.0)), &pattern).unwrap_err();
        assert!(matches!(e, GridError::Ambiguous { .. }), "{e}");
        // Rows and columns swapped in the image (board turned 90 degrees)
        // but 70 degrees is still unambiguous.
        assert!(find_grid(&blobs_of(&grid_pts(6, 4, 70.0)), &pattern).is_ok());
    }
}
