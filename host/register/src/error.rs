//! The refusals of the registration layer. Every variant says what is wrong
//! with the input and what the person feeding it can do about it; a refused
//! registration produces no transform at all.

use std::fmt;

/// Why a registration (paired, unordered, or a frame from markers) was refused.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum RegistrationError {
    /// Fewer points than the computation needs.
    TooFewPoints { got: usize, need: usize },
    /// More points than the correspondence search accepts.
    TooManyPoints { got: usize, max: usize },
    /// Ordered sets of different sizes.
    CountMismatch { fixed: usize, moving: usize },
    /// A coordinate is NaN or infinite.
    NotFinite { set: &'static str, index: usize },
    /// The points (nearly) coincide.
    Coincident { set: &'static str, spread_mm: f64 },
    /// The points lie (nearly) on a line: rotation about that line is
    /// undetermined. `ratio` is the second singular value of the centred
    /// points over the first, refused below `min_ratio`.
    NearCollinear {
        set: &'static str,
        ratio: f64,
        min_ratio: f64,
    },
    /// Unordered sets: no assignment of the smaller set into the larger one
    /// keeps every inter-marker distance within the tolerance.
    NoCorrespondence {
        tolerance_mm: f64,
        smaller: usize,
        larger: usize,
    },
    /// Unordered sets: two or more assignments fit within the tolerance.
    Ambiguous {
        candidates: usize,
        best_fre_mm: f64,
        second_fre_mm: f64,
        tolerance_mm: f64,
    },
    /// The correspondence search exceeded its node budget (many points with
    /// nearly equal distances).
    SearchTooLarge { nodes: usize },
    /// The marker spheres' winding (the order they are listed in) does not
    /// set which side of their plane the normal points to.
    NoWinding { set: &'static str },
    /// The pelvis marker index is not 0, 1 or 2.
    BadPelvisIndex { index: usize },
    /// A stated quantity (FLE, tolerance) is negative or not finite.
    BadParameter { name: &'static str, value: f64 },
}

impl fmt::Display for RegistrationError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use RegistrationError::*;
        match self {
            TooFewPoints { got, need } => write!(
                f,
                "{got} point(s) given, at least {need} needed: localise more markers"
            ),
            TooManyPoints { got, max } => write!(
                f,
                "{got} points given, the correspondence search takes at most {max}: \
                 give the pairs in order or remove points"
            ),
            CountMismatch { fixed, moving } => write!(
                f,
                "ordered registration needs as many fixed as moving points \
                 (fixed {fixed}, moving {moving}): fix the lists or use --unordered"
            ),
            NotFinite { set, index } => write!(
                f,
                "{set} point {index} has a NaN or infinite coordinate: re-measure it"
            ),
            Coincident { set, spread_mm } => write!(
                f,
                "the {set} points coincide (RMS spread {spread_mm:.3e} mm): \
                 place markers apart from each other"
            ),
            NearCollinear {
                set,
                ratio,
                min_ratio,
            } => write!(
                f,
                "the {set} points are nearly collinear (second/first singular value of \
                 the centred points {ratio:.4} < {min_ratio}): the rotation about their \
                 line is undetermined; move a marker off the line"
            ),
            NoCorrespondence {
                tolerance_mm,
                smaller,
                larger,
            } => write!(
                f,
                "no assignment of the {smaller} points into the {larger} points keeps \
                 every inter-marker distance within {tolerance_mm} mm: check that both \
                 lists show the same markers, or raise the tolerance"
            ),
            Ambiguous {
                candidates,
                best_fre_mm,
                second_fre_mm,
                tolerance_mm,
            } => write!(
                f,
                "{candidates} marker assignments fit within {tolerance_mm} mm \
                 (FRE {best_fre_mm:.3} mm and {second_fre_mm:.3} mm): the layout is \
                 (nearly) symmetric; give the pairs in order or make the layout asymmetric"
            ),
            SearchTooLarge { nodes } => write!(
                f,
                "the correspondence search gave up after {nodes} nodes: too many similar \
                 distances; give the pairs in order"
            ),
            NoWinding { set } => write!(
                f,
                "the {set} spheres, in the order given, do not wind around their centroid: \
                 list them in order around the marker (counter-clockwise seen from +x)"
            ),
            BadPelvisIndex { index } => {
                write!(f, "pelvis marker index {index} is not 0, 1 or 2")
            }
            BadParameter { name, value } => {
                write!(f, "{name} = {value} must be finite and not negative")
            }
        }
    }
}

impl std::error::Error for RegistrationError {}
