//! Synthetic CT phantoms with their ground truth, for the marker detector's
//! tests, the CT trials (issue 11, section 5) and `navi ct phantom`.
//!
//! A phantom is a body-like elliptic cylinder of soft tissue in air lying on a
//! patient table, with a bone-like elongated blob, a contrast-filled vessel,
//! a target board (a plate carrying 2, 4 and 10 mm target spheres) and at least
//! three spherical skin markers (optionally holed for the touch probe of
//! registration strategy I) resting on the skin. Objects are placed in DICOM
//! patient coordinates (LPS, mm; the body axis along S = +z); the voxel grid can
//! be axial or rotated any way, so the slice axis need not be the patient's z.
//! Voxels next to an edge are supersampled (partial volume), then white
//! Gaussian noise is added. Everything is deterministic for a seed (a small
//! SplitMix64 generator of our own, no global RNG).
//!
//! Materials (HU, chosen to look like a real scan): air -1000, soft tissue 40,
//! carbon-fibre table 250, bone 700, iodine-contrast vessel 300, acrylic board
//! 120, target beads 500, skin markers 900 (PTFE-like dense plastic: real CT
//! skin markers are dense plastic or ceramic, 300-1200 HU, so they stand out
//! from soft tissue and contrast but overlap bone: shape, not density, tells
//! them apart).

use crate::volume::{Volume, VolumeGeometry};
use nalgebra::{Rotation3, Unit, Vector3};
use serde::{Deserialize, Serialize};

/// HU of the phantom's materials (see the module doc).
pub mod hu {
    pub const AIR: f32 = -1000.0;
    pub const SOFT_TISSUE: f32 = 40.0;
    pub const TABLE: f32 = 250.0;
    pub const BONE: f32 = 700.0;
    pub const CONTRAST: f32 = 300.0;
    pub const BOARD: f32 = 120.0;
    pub const TARGET: f32 = 500.0;
    pub const MARKER: f32 = 900.0;
}

/// How the voxel grid is turned in patient space.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Orientation {
    /// i = L, j = P, k = S (an ordinary axial series).
    Axial,
    /// The axial axes rotated by `angle_deg` about `axis_lps` (any direction,
    /// normalised here): oblique, coronal (90 deg about L) or sagittal series.
    Rotated { axis_lps: [f64; 3], angle_deg: f64 },
}

/// The probe hole in a skin marker (strategy I: the probe tip is placed in each
/// marker's hole). It opens on the marker's outer side, along the skin normal.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MarkerHole {
    pub shape: HoleShape,
    /// Radius at the opening, mm.
    pub radius_mm: f64,
    /// Depth from the sphere's surface towards its centre, mm (less than the diameter).
    pub depth_mm: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HoleShape {
    Cylinder,
    /// Narrows to a point at the bottom (a drill-point hole the probe tip centres in).
    Cone,
}

/// Where one skin marker sits: on the body's skin at `angle_deg` around the
/// body axis (0 = anterior midline, +90 = patient left, -90 = patient right)
/// and `z_mm` along the body axis (S) from the volume centre.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MarkerPlacement {
    pub angle_deg: f64,
    pub z_mm: f64,
}

/// Everything that defines a phantom. [`PhantomSpec::default`] is a 256 x 256 x 60
/// axial series (0.8 mm pixels, 2 mm slices) with four holed 12 mm markers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhantomSpec {
    /// Voxels along i, j, k.
    pub dims: [usize; 3],
    /// Spacing along i, j (in-plane pixel size) and k (slice spacing = thickness), mm.
    pub spacing_mm: [f64; 3],
    pub orientation: Orientation,
    /// LPS position of the volume's centre, mm.
    pub center_lps_mm: [f64; 3],
    /// Standard deviation of the white noise added to every voxel, HU.
    pub noise_std_hu: f64,
    /// Sub-samples per axis in voxels near an edge (1 = no partial volume).
    pub supersampling: usize,
    pub seed: u64,
    /// Move markers by a few degrees / mm and the grid by up to half a voxel,
    /// drawn from the seed, so that seeds differ in sub-voxel phase.
    pub jitter: bool,
    /// Body ellipse semi-axes (left-right, anterior-posterior), mm.
    pub body_semi_axes_mm: [f64; 2],
    pub marker_diameter_mm: f64,
    pub marker_hu: f32,
    pub marker_hole: Option<MarkerHole>,
    /// How far a marker is pressed into the skin, as a fraction of its radius.
    pub marker_embed_frac: f64,
    /// At least 3, not collinear.
    pub markers: Vec<MarkerPlacement>,
    /// Diameters of the target spheres on the board, mm (the thesis: 2, 4, 10).
    pub target_diameters_mm: Vec<f64>,
    /// Diameter of the contrast-filled vessel, mm.
    pub vessel_diameter_mm: f64,
    /// Series Instance UID given to the volume.
    pub series_uid: String,
}

impl Default for PhantomSpec {
    fn default() -> Self {
        Self::for_grid([256, 256, 60], [0.8, 0.8, 2.0], Orientation::Axial)
    }
}

impl PhantomSpec {
    /// A phantom scaled to the given grid: body ellipse 72 % x 54 % of the
    /// in-plane field of view, four 12 mm markers with a 2 mm x 4 mm conical
    /// probe hole (two superior left/right like the thesis's clavicle markers,
    /// one inferior midline like its pelvis marker, one lateral), the 2/4/10 mm
    /// target board, noise 15 HU, supersampling 4, seed 1.
    pub fn for_grid(dims: [usize; 3], spacing_mm: [f64; 3], orientation: Orientation) -> Self {
        let fov_i = dims[0] as f64 * spacing_mm[0];
        let fov_j = dims[1] as f64 * spacing_mm[1];
        let fov_k = dims[2] as f64 * spacing_mm[2];
        let d = 12.0;
        // Markers within the slab |z| <= z_max, well clear of the first/last slice.
        let z_max = (0.5 * fov_k - d).max(0.0) * 0.6;
        Self {
            dims,
            spacing_mm,
            orientation,
            center_lps_mm: [10.0, -20.0, 350.0],
            noise_std_hu: 15.0,
            supersampling: 4,
            seed: 1,
            jitter: true,
            body_semi_axes_mm: [0.36 * fov_i, 0.27 * fov_j],
            marker_diameter_mm: d,
            marker_hu: hu::MARKER,
            marker_hole: Some(MarkerHole {
                shape: HoleShape::Cone,
                radius_mm: 1.0,
                depth_mm: 4.0,
            }),
            marker_embed_frac: 0.15,
            markers: vec![
                MarkerPlacement {
                    angle_deg: -40.0,
                    z_mm: z_max,
                },
                MarkerPlacement {
                    angle_deg: 40.0,
                    z_mm: z_max,
                },
                MarkerPlacement {
                    angle_deg: 0.0,
                    z_mm: -z_max,
                },
                MarkerPlacement {
                    angle_deg: 75.0,
                    z_mm: 0.0,
                },
            ],
            target_diameters_mm: vec![2.0, 4.0, 10.0],
            vessel_diameter_mm: d,
            series_uid: "2.25.1".into(),
        }
    }
}

/// A skin marker as built.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MarkerTruth {
    pub center_lps_mm: [f64; 3],
    pub diameter_mm: f64,
    /// Outward skin normal at the marker = the probe hole's axis (towards the opening).
    pub outward_normal_lps: [f64; 3],
    /// Bottom of the probe hole (where a touch probe's tip rests), LPS mm;
    /// `None` for a marker without a hole.
    pub hole_bottom_lps_mm: Option<[f64; 3]>,
}

/// A target sphere on the board.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SphereTruth {
    pub center_lps_mm: [f64; 3],
    pub diameter_mm: f64,
}

/// The ground truth written beside a phantom (`truth.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PhantomTruth {
    pub spec: PhantomSpec,
    /// Voxel (0, 0, 0) in LPS after jitter, mm (as in the volume's geometry).
    pub origin_lps_mm: [f64; 3],
    pub markers: Vec<MarkerTruth>,
    pub targets: Vec<SphereTruth>,
}

/// Why a phantom cannot be built from a spec.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum PhantomError {
    /// A dimension is zero or the volume would exceed 512 M voxels.
    BadDims { dims: [usize; 3] },
    /// A spacing is not finite and positive.
    BadSpacing { spacing_mm: [f64; 3] },
    /// Fewer than 3 markers, or they lie (nearly) on one line.
    MarkerLayout { reason: &'static str },
    /// A size, HU or noise parameter is out of range.
    BadParameter { name: &'static str },
    /// A marker does not lie wholly inside the volume.
    MarkerOutsideVolume {
        index: usize,
        center_lps_mm: [f64; 3],
    },
}

impl std::fmt::Display for PhantomError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::BadDims { dims } => write!(
                f,
                "phantom dimensions {dims:?} are zero or too large: give 1..=2048 voxels per axis"
            ),
            Self::BadSpacing { spacing_mm } => write!(
                f,
                "phantom spacing {spacing_mm:?} mm must be finite and positive"
            ),
            Self::MarkerLayout { reason } => write!(f, "skin marker layout refused: {reason}"),
            Self::BadParameter { name } => write!(f, "phantom parameter `{name}` is out of range"),
            Self::MarkerOutsideVolume {
                index,
                center_lps_mm,
            } => write!(
                f,
                "skin marker {index} at {center_lps_mm:?} mm is not wholly inside the volume: \
                 enlarge the volume or move the marker (z_mm, angle_deg)"
            ),
        }
    }
}

impl std::error::Error for PhantomError {}

/// SplitMix64: a tiny, well-mixed seeded generator (no global state).
#[derive(Debug, Clone)]
pub struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.uniform()
    }

    /// Two independent standard normals (Box-Muller).
    pub fn normal_pair(&mut self) -> (f64, f64) {
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let a = std::f64::consts::TAU * u2;
        (r * a.cos(), r * a.sin())
    }
}

/// One solid of the phantom, in LPS mm.
#[derive(Debug, Clone)]
enum Shape {
    /// Infinite along z; semi-axes a (x), b (y).
    EllipticCylinderZ {
        c: Vector3<f64>,
        a: f64,
        b: f64,
    },
    /// Axis-aligned box (LPS axes).
    Box {
        c: Vector3<f64>,
        half: Vector3<f64>,
    },
    /// Ellipsoid; `axes` are its unit axes (columns of a rotation), `semi` the semi-axes.
    Ellipsoid {
        c: Vector3<f64>,
        axes: Rotation3<f64>,
        semi: Vector3<f64>,
    },
    /// Infinite cylinder through `p` along unit `dir`.
    Cylinder {
        p: Vector3<f64>,
        dir: Vector3<f64>,
        r: f64,
    },
    Sphere {
        c: Vector3<f64>,
        r: f64,
    },
    /// A sphere with an optional hole along `n` (unit, outward).
    Marker {
        c: Vector3<f64>,
        r: f64,
        n: Vector3<f64>,
        hole: Option<MarkerHole>,
    },
}

impl Shape {
    fn contains(&self, p: &Vector3<f64>) -> bool {
        match self {
            Self::EllipticCylinderZ { c, a, b } => {
                let d = p - c;
                (d.x / a).powi(2) + (d.y / b).powi(2) <= 1.0
            }
            Self::Box { c, half } => {
                let d = p - c;
                d.x.abs() <= half.x && d.y.abs() <= half.y && d.z.abs() <= half.z
            }
            Self::Ellipsoid { c, axes, semi } => {
                let l = axes.inverse_transform_vector(&(p - c));
                l.component_div(semi).norm_squared() <= 1.0
            }
            Self::Cylinder { p: q, dir, r } => {
                let d = p - q;
                (d - dir * d.dot(dir)).norm_squared() <= r * r
            }
            Self::Sphere { c, r } => (p - c).norm_squared() <= r * r,
            Self::Marker { c, r, n, hole } => {
                let d = p - c;
                if d.norm_squared() > r * r {
                    return false;
                }
                match hole {
                    None => true,
                    Some(h) => !in_hole(&d, *r, n, h),
                }
            }
        }
    }

    /// True if the shape's surface may pass within `h` mm of `p` (conservative).
    fn near(&self, p: &Vector3<f64>, h: f64) -> bool {
        match self {
            Self::EllipticCylinderZ { c, a, b } => {
                let d = p - c;
                let k = ((d.x / a).powi(2) + (d.y / b).powi(2)).sqrt();
                // |grad k| <= 1/min(a, b): the distance is at least |k - 1| min(a, b).
                (k - 1.0).abs() * a.min(*b) <= h
            }
            Self::Box { c, half } => {
                let d = p - c;
                let q = Vector3::new(d.x.abs(), d.y.abs(), d.z.abs()) - half;
                let outside = q.map(|v| v.max(0.0)).norm();
                let sd = if outside > 0.0 { outside } else { -q.max() };
                sd.abs() <= h
            }
            Self::Ellipsoid { c, axes, semi } => {
                let l = axes.inverse_transform_vector(&(p - c));
                (l.component_div(semi).norm() - 1.0).abs() * semi.min() <= h
            }
            Self::Cylinder { p: q, dir, r } => {
                let d = p - q;
                ((d - dir * d.dot(dir)).norm() - r).abs() <= h
            }
            Self::Sphere { c, r } => ((p - c).norm() - r).abs() <= h,
            Self::Marker { c, r, n, hole } => {
                let d = p - c;
                if ((d.norm()) - r).abs() <= h {
                    return true;
                }
                match hole {
                    None => false,
                    Some(hl) => {
                        let s = d.dot(n);
                        let radial = (d - n * s).norm();
                        s >= r - hl.depth_mm - h && s <= r + h && radial <= hl.radius_mm + h
                    }
                }
            }
        }
    }
}

/// Is `d` (from the marker centre) inside the probe hole?
fn in_hole(d: &Vector3<f64>, r: f64, n: &Vector3<f64>, h: &MarkerHole) -> bool {
    let s = d.dot(n);
    let bottom = r - h.depth_mm;
    if s < bottom {
        return false;
    }
    let radial = (d - n * s).norm();
    let allowed = match h.shape {
        HoleShape::Cylinder => h.radius_mm,
        // Radius grows linearly from 0 at the bottom to radius_mm at the sphere's
        // outer pole (s = r); beyond the pole the hole continues at that slope.
        HoleShape::Cone => h.radius_mm * (s - bottom) / h.depth_mm,
    };
    radial <= allowed
}

struct Solid {
    shape: Shape,
    hu: f32,
    bound: Bound,
}

/// A bounding sphere, to skip far solids cheaply (`None`: unbounded).
struct Bound(Option<(Vector3<f64>, f64)>);

impl Bound {
    fn may_touch(&self, p: &Vector3<f64>, h: f64) -> bool {
        self.0
            .is_none_or(|(c, r)| (p - c).norm_squared() <= (r + h) * (r + h))
    }
}

impl Shape {
    fn bound(&self) -> Bound {
        Bound(match self {
            Self::Box { c, half } if half.max() < 1e5 => Some((*c, half.norm())),
            Self::Ellipsoid { c, semi, .. } => Some((*c, semi.max())),
            Self::Sphere { c, r } => Some((*c, *r)),
            Self::Marker { c, r, .. } => Some((*c, *r)),
            _ => None,
        })
    }
}

/// The solids of a spec in paint order (first = on top), plus the truth.
fn build_scene(
    spec: &PhantomSpec,
    rng: &mut SplitMix64,
) -> (Vec<Solid>, Vec<MarkerTruth>, Vec<SphereTruth>) {
    let c = Vector3::from(spec.center_lps_mm);
    let [a, b] = spec.body_semi_axes_mm;
    let rm = spec.marker_diameter_mm / 2.0;
    let mut solids = Vec::new();
    let mut markers = Vec::new();
    for m in &spec.markers {
        let (mut ang, mut z) = (m.angle_deg, m.z_mm);
        if spec.jitter {
            ang += rng.range(-3.0, 3.0);
            z += rng.range(-2.0, 2.0);
        }
        let t = ang.to_radians();
        // Anterior is -y (P is +y).
        let surf = Vector3::new(a * t.sin(), -b * t.cos(), 0.0);
        let n = Vector3::new(surf.x / (a * a), surf.y / (b * b), 0.0).normalize();
        let centre = c + surf + n * (rm * (1.0 - spec.marker_embed_frac)) + Vector3::z() * z;
        solids.push(Solid {
            shape: Shape::Marker {
                c: centre,
                r: rm,
                n,
                hole: spec.marker_hole.clone(),
            },
            hu: spec.marker_hu,
            bound: Bound(None),
        });
        markers.push(MarkerTruth {
            center_lps_mm: centre.into(),
            diameter_mm: spec.marker_diameter_mm,
            outward_normal_lps: n.into(),
            hole_bottom_lps_mm: spec
                .marker_hole
                .as_ref()
                .map(|h| (centre + n * (rm - h.depth_mm)).into()),
        });
    }
    // The target board: a 4 mm acrylic plate (coronal) in the anterior half of
    // the body; the beads rest on its anterior face, spread left to right.
    let plate_y = -0.3 * b;
    let plate_half = Vector3::new(0.35 * a, 2.0, 0.25 * a);
    let mut targets = Vec::new();
    let nt = spec.target_diameters_mm.len();
    for (t, &dt) in spec.target_diameters_mm.iter().enumerate() {
        let x = if nt > 1 {
            -0.25 * a + 0.5 * a * t as f64 / (nt - 1) as f64
        } else {
            0.0
        };
        let centre = c + Vector3::new(x, plate_y - plate_half.y - dt / 2.0, 0.0);
        solids.push(Solid {
            shape: Shape::Sphere {
                c: centre,
                r: dt / 2.0,
            },
            hu: hu::TARGET,
            bound: Bound(None),
        });
        targets.push(SphereTruth {
            center_lps_mm: centre.into(),
            diameter_mm: dt,
        });
    }
    solids.push(Solid {
        shape: Shape::Box {
            c: c + Vector3::new(0.0, plate_y, 0.0),
            half: plate_half,
        },
        hu: hu::BOARD,
        bound: Bound(None),
    });
    // A contrast-filled vessel, tilted 20 deg from the body axis, left-posterior.
    let tilt = 20f64.to_radians();
    solids.push(Solid {
        shape: Shape::Cylinder {
            p: c + Vector3::new(0.45 * a, 0.2 * b, 0.0),
            dir: Vector3::new(0.0, tilt.sin(), tilt.cos()),
            r: spec.vessel_diameter_mm / 2.0,
        },
        hu: hu::CONTRAST,
        bound: Bound(None),
    });
    // A bone-like elongated blob (a rib or femur piece), right-posterior, tilted.
    let axes = Rotation3::from_axis_angle(&Unit::new_normalize(Vector3::new(1.0, 1.0, 0.0)), 0.5);
    solids.push(Solid {
        shape: Shape::Ellipsoid {
            c: c + Vector3::new(-0.4 * a, 0.45 * b, 0.0),
            axes,
            semi: Vector3::new(0.09 * a, 0.12 * b, 0.5 * a),
        },
        hu: hu::BONE,
        bound: Bound(None),
    });
    // The patient table: a 12 mm slab just under the body (posterior), wider than it.
    solids.push(Solid {
        shape: Shape::Box {
            c: c + Vector3::new(0.0, b + 6.0, 0.0),
            half: Vector3::new(1.3 * a, 6.0, 1e6),
        },
        hu: hu::TABLE,
        bound: Bound(None),
    });
    solids.push(Solid {
        shape: Shape::EllipticCylinderZ { c, a, b },
        hu: hu::SOFT_TISSUE,
        bound: Bound(None),
    });
    for s in &mut solids {
        s.bound = s.shape.bound();
    }
    (solids, markers, targets)
}

/// HU of the voxel centred at `p`: the top solid there, or the mean over the
/// sub-samples `sub` when a surface passes within `half_diag` mm. Only the
/// solids `active` near the voxel's block are tested (`fallback`: the HU of
/// the block's first far solid that contains it). Solids whose surface is not
/// near are constant over the voxel, so only the near ones above the first
/// far solid containing `p` are tested per sub-sample.
fn voxel_value(
    solids: &[Solid],
    active: &[usize],
    fallback: f32,
    p: &Vector3<f64>,
    half_diag: f64,
    sub: &[Vector3<f64>],
) -> f32 {
    let mut near = [0usize; 16];
    let mut n_near = 0;
    let mut fallback = fallback;
    for &idx in active {
        let s = &solids[idx];
        if !s.bound.may_touch(p, half_diag) {
            continue;
        }
        if !sub.is_empty() && n_near < near.len() && s.shape.near(p, half_diag) {
            near[n_near] = idx;
            n_near += 1;
        } else if s.shape.contains(p) {
            fallback = s.hu;
            break;
        }
    }
    if n_near == 0 {
        return fallback;
    }
    let mut sum = 0f32;
    for o in sub {
        let q = p + o;
        sum += near[..n_near]
            .iter()
            .find(|&&idx| solids[idx].shape.contains(&q))
            .map_or(fallback, |&idx| solids[idx].hu);
    }
    sum / sub.len() as f32
}

fn check_spec(spec: &PhantomSpec) -> Result<(), PhantomError> {
    let dims = spec.dims;
    if dims.iter().any(|&n| n == 0 || n > 2048) || dims.iter().product::<usize>() > 512 << 20 {
        return Err(PhantomError::BadDims { dims });
    }
    if !spec.spacing_mm.iter().all(|s| s.is_finite() && *s > 0.0) {
        return Err(PhantomError::BadSpacing {
            spacing_mm: spec.spacing_mm,
        });
    }
    let finite_pos = |v: f64| v.is_finite() && v > 0.0;
    if !finite_pos(spec.marker_diameter_mm) {
        return Err(PhantomError::BadParameter {
            name: "marker_diameter_mm",
        });
    }
    if !spec.body_semi_axes_mm.iter().all(|&v| finite_pos(v)) {
        return Err(PhantomError::BadParameter {
            name: "body_semi_axes_mm",
        });
    }
    if !(spec.noise_std_hu.is_finite() && spec.noise_std_hu >= 0.0) {
        return Err(PhantomError::BadParameter {
            name: "noise_std_hu",
        });
    }
    if !(1..=8).contains(&spec.supersampling) {
        return Err(PhantomError::BadParameter {
            name: "supersampling",
        });
    }
    if !spec.marker_hu.is_finite()
        || !(0.0..1.0).contains(&spec.marker_embed_frac)
        || !spec.center_lps_mm.iter().all(|v| v.is_finite())
    {
        return Err(PhantomError::BadParameter {
            name: "marker_hu / marker_embed_frac / center_lps_mm",
        });
    }
    if !spec.target_diameters_mm.iter().all(|&d| finite_pos(d))
        || !finite_pos(spec.vessel_diameter_mm)
    {
        return Err(PhantomError::BadParameter {
            name: "target_diameters_mm / vessel_diameter_mm",
        });
    }
    if let Some(h) = &spec.marker_hole {
        if !finite_pos(h.radius_mm)
            || !finite_pos(h.depth_mm)
            || h.depth_mm >= spec.marker_diameter_mm
        {
            return Err(PhantomError::BadParameter {
                name: "marker_hole",
            });
        }
    }
    if let Orientation::Rotated {
        axis_lps,
        angle_deg,
    } = &spec.orientation
    {
        let axis = Vector3::from(*axis_lps);
        if !(axis.norm() > 1e-9 && angle_deg.is_finite()) {
            return Err(PhantomError::BadParameter {
                name: "orientation",
            });
        }
    }
    if spec.markers.len() < 3 {
        return Err(PhantomError::MarkerLayout {
            reason: "give at least 3 skin markers",
        });
    }
    if spec
        .markers
        .iter()
        .any(|m| !(m.angle_deg.is_finite() && m.z_mm.is_finite()))
    {
        return Err(PhantomError::MarkerLayout {
            reason: "a marker placement is not finite",
        });
    }
    Ok(())
}

/// Smallest spread of the points across their best-fit line, mm (0 if collinear).
fn spread_off_line_mm(points: &[Vector3<f64>]) -> f64 {
    let n = points.len() as f64;
    let mean = points.iter().sum::<Vector3<f64>>() / n;
    let mut cov = nalgebra::Matrix3::zeros();
    for p in points {
        let d = p - mean;
        cov += d * d.transpose();
    }
    let mut ev: Vec<f64> = cov.symmetric_eigenvalues().iter().copied().collect();
    ev.sort_by(f64::total_cmp);
    // Second-largest eigenvalue: spread perpendicular to the main direction.
    (ev[1].max(0.0) / n).sqrt()
}

/// Builds the phantom: the volume (HU) and its ground truth.
///
/// Fails on a bad spec or when a marker would not lie wholly inside the grid.
pub fn generate(spec: &PhantomSpec) -> Result<(Volume, PhantomTruth), PhantomError> {
    check_spec(spec)?;
    let mut rng = SplitMix64::new(spec.seed);
    let (solids, markers, targets) = build_scene(spec, &mut rng);
    let centres: Vec<Vector3<f64>> = markers
        .iter()
        .map(|m| Vector3::from(m.center_lps_mm))
        .collect();
    if spread_off_line_mm(&centres) < (0.25 * spec.marker_diameter_mm).max(2.0) {
        return Err(PhantomError::MarkerLayout {
            reason: "the markers lie (nearly) on one line: spread them over the body",
        });
    }

    let rot = match &spec.orientation {
        Orientation::Axial => Rotation3::identity(),
        Orientation::Rotated {
            axis_lps,
            angle_deg,
        } => Rotation3::from_axis_angle(
            &Unit::new_normalize(Vector3::from(*axis_lps)),
            angle_deg.to_radians(),
        ),
    };
    let [sx, sy, sz] = spec.spacing_mm;
    let [nx, ny, nz] = spec.dims;
    let dirs = [rot * Vector3::x(), rot * Vector3::y(), rot * Vector3::z()];
    let mut half_extent = [
        (nx as f64 - 1.0) / 2.0,
        (ny as f64 - 1.0) / 2.0,
        (nz as f64 - 1.0) / 2.0,
    ];
    if spec.jitter {
        for h in &mut half_extent {
            *h += rng.range(-0.5, 0.5);
        }
    }
    let origin = Vector3::from(spec.center_lps_mm)
        - dirs[0] * (half_extent[0] * sx)
        - dirs[1] * (half_extent[1] * sy)
        - dirs[2] * (half_extent[2] * sz);
    let geometry = VolumeGeometry {
        origin_lps_mm: origin,
        i_dir_lps: dirs[0],
        j_dir_lps: dirs[1],
        k_dir_lps: dirs[2],
        spacing_mm: spec.spacing_mm,
    };
    for (index, m) in markers.iter().enumerate() {
        let v = geometry.lps_to_voxel(&Vector3::from(m.center_lps_mm));
        let rm = m.diameter_mm / 2.0;
        let inside = (0..3).all(|a| {
            let margin = rm / spec.spacing_mm[a] + 1.0;
            v[a] >= margin && v[a] <= spec.dims[a] as f64 - 1.0 - margin
        });
        if !inside {
            return Err(PhantomError::MarkerOutsideVolume {
                index,
                center_lps_mm: m.center_lps_mm,
            });
        }
    }

    let half_diag = 0.5 * (sx * sx + sy * sy + sz * sz).sqrt();
    let ss = spec.supersampling;
    let offsets: Vec<f64> = (0..ss)
        .map(|a| (a as f64 + 0.5) / ss as f64 - 0.5)
        .collect();
    let (di, dj, dk) = (dirs[0] * sx, dirs[1] * sy, dirs[2] * sz);
    // Sub-sample offsets within a voxel, LPS mm (none without supersampling).
    let mut sub = Vec::new();
    if ss > 1 {
        for &oz in &offsets {
            for &oy in &offsets {
                for &ox in &offsets {
                    sub.push(di * ox + dj * oy + dk * oz);
                }
            }
        }
    }
    let mut hu_data = vec![0f32; nx * ny * nz];
    // Blocks of B^3 voxels: a solid whose surface is not near the block is
    // constant over it, so each voxel only tests the few solids near its block.
    const B: usize = 8;
    let block_half_diag = 0.5 * (B as f64) * (sx * sx + sy * sy + sz * sz).sqrt() + half_diag;
    let mut active = Vec::with_capacity(solids.len());
    for bk in (0..nz).step_by(B) {
        for bj in (0..ny).step_by(B) {
            for bi in (0..nx).step_by(B) {
                let centre = origin
                    + di * (bi as f64 + (B as f64 - 1.0) / 2.0)
                    + dj * (bj as f64 + (B as f64 - 1.0) / 2.0)
                    + dk * (bk as f64 + (B as f64 - 1.0) / 2.0);
                active.clear();
                let mut block_fallback = hu::AIR;
                for (idx, solid) in solids.iter().enumerate() {
                    if !solid.bound.may_touch(&centre, block_half_diag) {
                        continue;
                    }
                    if solid.shape.near(&centre, block_half_diag) {
                        active.push(idx);
                    } else if solid.shape.contains(&centre) {
                        block_fallback = solid.hu;
                        break;
                    }
                }
                for k in bk..(bk + B).min(nz) {
                    for j in bj..(bj + B).min(ny) {
                        let row = origin + dj * j as f64 + dk * k as f64;
                        let base = nx * (j + ny * k);
                        for i in bi..(bi + B).min(nx) {
                            let p = row + di * i as f64;
                            hu_data[base + i] =
                                voxel_value(&solids, &active, block_fallback, &p, half_diag, &sub);
                        }
                    }
                }
            }
        }
    }
    if spec.noise_std_hu > 0.0 {
        let s = spec.noise_std_hu;
        let mut chunks = hu_data.chunks_exact_mut(2);
        for pair in &mut chunks {
            let (g0, g1) = rng.normal_pair();
            pair[0] += (g0 * s) as f32;
            pair[1] += (g1 * s) as f32;
        }
        if let [last] = chunks.into_remainder() {
            *last += (rng.normal_pair().0 * s) as f32;
        }
    }
    let volume = Volume::new(spec.dims, hu_data, geometry, spec.series_uid.clone())
        .map_err(|_| PhantomError::BadDims { dims: spec.dims })?;
    let truth = PhantomTruth {
        spec: spec.clone(),
        origin_lps_mm: origin.into(),
        markers,
        targets,
    };
    Ok((volume, truth))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> PhantomSpec {
        let mut s = PhantomSpec::for_grid([96, 96, 24], [1.0, 1.0, 2.0], Orientation::Axial);
        s.supersampling = 2;
        s
    }

    #[test]
    fn same_seed_same_volume_other_seed_other_noise() {
        let (a, ta) = generate(&small()).unwrap();
        let (b, tb) = generate(&small()).unwrap();
        assert_eq!(a, b);
        assert_eq!(ta, tb);
        let mut s = small();
        s.seed = 2;
        let (c, _) = generate(&s).unwrap();
        assert_ne!(a.hu, c.hu);
    }

    #[test]
    fn marker_centre_voxel_is_marker_and_body_is_tissue() {
        let mut s = small();
        s.noise_std_hu = 0.0;
        let (v, t) = generate(&s).unwrap();
        for m in &t.markers {
            let ijk = v.geometry.lps_to_voxel(&Vector3::from(m.center_lps_mm));
            let (i, j, k) = (
                ijk[0].round() as usize,
                ijk[1].round() as usize,
                ijk[2].round() as usize,
            );
            assert!(v.get(i, j, k).unwrap() > 800.0);
        }
        let c = v.geometry.lps_to_voxel(&Vector3::from(s.center_lps_mm));
        let centre = v.get(c[0] as usize, c[1] as usize, c[2] as usize).unwrap();
        assert_eq!(centre, hu::SOFT_TISSUE);
        assert_eq!(v.get(0, 0, 0).unwrap(), hu::AIR);
    }

    #[test]
    fn block_culling_gives_the_same_voxels_as_testing_every_solid() {
        let mut spec = PhantomSpec::for_grid(
            [40, 36, 20],
            [1.5, 1.5, 2.5],
            Orientation::Rotated {
                axis_lps: [1.0, 0.5, 0.2],
                angle_deg: 30.0,
            },
        );
        spec.noise_std_hu = 0.0;
        spec.supersampling = 3;
        for m in &mut spec.markers {
            m.z_mm = 0.0;
        }
        spec.markers[2].z_mm = 8.0;
        spec.marker_diameter_mm = 8.0;
        let (v, _) = generate(&spec).unwrap();
        let (solids, _, _) = build_scene(&spec, &mut SplitMix64::new(spec.seed));
        let g = &v.geometry;
        let (di, dj, dk) = (
            g.i_dir_lps * g.spacing_mm[0],
            g.j_dir_lps * g.spacing_mm[1],
            g.k_dir_lps * g.spacing_mm[2],
        );
        let o = [-1.0 / 3.0, 0.0, 1.0 / 3.0];
        let sub: Vec<Vector3<f64>> = (0..27)
            .map(|n| di * o[n % 3] + dj * o[(n / 3) % 3] + dk * o[n / 9])
            .collect();
        let half_diag = 0.5 * g.spacing_mm.iter().map(|s| s * s).sum::<f64>().sqrt();
        let all: Vec<usize> = (0..solids.len()).collect();
        let mut differ = 0;
        for k in 0..v.dims[2] {
            for j in 0..v.dims[1] {
                for i in 0..v.dims[0] {
                    let p = g.voxel_to_lps([i as f64, j as f64, k as f64]);
                    let want = voxel_value(&solids, &all, hu::AIR, &p, half_diag, &sub);
                    if (v.get(i, j, k).unwrap() - want).abs() > 1e-3 {
                        differ += 1;
                    }
                }
            }
        }
        assert_eq!(differ, 0);
    }

    #[test]
    fn refuses_bad_specs() {
        let mut s = small();
        s.markers.truncate(2);
        assert!(matches!(
            generate(&s),
            Err(PhantomError::MarkerLayout { .. })
        ));
        let mut s = small();
        s.jitter = false;
        for m in &mut s.markers {
            m.angle_deg = 0.0;
        }
        assert!(matches!(
            generate(&s),
            Err(PhantomError::MarkerLayout { .. })
        ));
        let mut s = small();
        s.markers[0].z_mm = 500.0;
        assert!(matches!(
            generate(&s),
            Err(PhantomError::MarkerOutsideVolume { index: 0, .. })
        ));
        let mut s = small();
        s.spacing_mm[2] = f64::NAN;
        assert!(matches!(generate(&s), Err(PhantomError::BadSpacing { .. })));
        let mut s = small();
        s.dims[1] = 0;
        assert!(matches!(generate(&s), Err(PhantomError::BadDims { .. })));
    }

    #[test]
    fn truth_round_trips_through_json() {
        let (_, t) = generate(&small()).unwrap();
        let json = serde_json::to_string(&t).unwrap();
        let back: PhantomTruth = serde_json::from_str(&json).unwrap();
        // serde_json parses floats to within an ulp or so, not bit-exactly.
        assert_eq!(back.spec, t.spec);
        assert_eq!(back.markers.len(), t.markers.len());
        for (a, b) in back.markers.iter().zip(&t.markers) {
            for (x, y) in a.center_lps_mm.iter().zip(&b.center_lps_mm) {
                assert!((x - y).abs() < 1e-9);
            }
        }
    }
}
