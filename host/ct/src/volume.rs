//! The CT volume: a grid of Hounsfield units and the affine map from voxel
//! indices to DICOM patient coordinates (LPS, mm). Loaders build it, the
//! marker detector and the planner read it; it knows nothing of files.

use nalgebra::{Matrix4, Vector3};

/// Why a volume cannot be built from the given parts.
#[derive(Debug, Clone, PartialEq)]
pub enum VolumeError {
    /// `hu.len()` is not `nx * ny * nz`.
    SizeMismatch { expected: usize, got: usize },
    /// A dimension is zero.
    Empty,
    /// A spacing is not finite and positive.
    BadSpacing([f64; 3]),
    /// The three axes are not unit length and mutually orthogonal (tolerance 1e-4).
    NotOrthonormal,
}

impl std::fmt::Display for VolumeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::SizeMismatch { expected, got } => write!(
                f,
                "volume has {got} voxels but its dimensions need {expected}"
            ),
            Self::Empty => write!(f, "volume has a zero dimension"),
            Self::BadSpacing(s) => write!(f, "voxel spacing {s:?} mm is not finite and positive"),
            Self::NotOrthonormal => write!(
                f,
                "volume axes are not orthonormal (oblique shear or gantry tilt is not supported)"
            ),
        }
    }
}

impl std::error::Error for VolumeError {}

/// Where the voxels sit in DICOM patient coordinates (LPS, mm).
///
/// Index order follows DICOM: `i` runs along a row (increasing column
/// index), `j` down the columns (increasing row index), `k` across slices.
#[derive(Debug, Clone, PartialEq)]
pub struct VolumeGeometry {
    /// Centre of voxel (0, 0, 0) in LPS, mm (the first slice's Image Position (Patient)).
    pub origin_lps_mm: Vector3<f64>,
    /// Unit direction of increasing `i` in LPS (Image Orientation (Patient), first triplet).
    pub i_dir_lps: Vector3<f64>,
    /// Unit direction of increasing `j` in LPS (Image Orientation (Patient), second triplet).
    pub j_dir_lps: Vector3<f64>,
    /// Unit direction of increasing `k` in LPS (from the sorted slice positions).
    pub k_dir_lps: Vector3<f64>,
    /// Spacing along `i`, `j`, `k`, mm. Note DICOM's Pixel Spacing is
    /// `[row spacing (j), column spacing (i)]`: loaders swap it into this order.
    pub spacing_mm: [f64; 3],
}

impl VolumeGeometry {
    /// Axis-aligned geometry (identity orientation) with the given origin and spacing.
    pub fn axial(origin_lps_mm: Vector3<f64>, spacing_mm: [f64; 3]) -> Self {
        Self {
            origin_lps_mm,
            i_dir_lps: Vector3::x(),
            j_dir_lps: Vector3::y(),
            k_dir_lps: Vector3::z(),
            spacing_mm,
        }
    }

    /// Checks spacing and orthonormality.
    pub fn validate(&self) -> Result<(), VolumeError> {
        if !self.spacing_mm.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(VolumeError::BadSpacing(self.spacing_mm));
        }
        let axes = [self.i_dir_lps, self.j_dir_lps, self.k_dir_lps];
        for (a, axis) in axes.iter().enumerate() {
            if (axis.norm() - 1.0).abs() > 1e-4 {
                return Err(VolumeError::NotOrthonormal);
            }
            for other in &axes[a + 1..] {
                if axis.dot(other).abs() > 1e-4 {
                    return Err(VolumeError::NotOrthonormal);
                }
            }
        }
        Ok(())
    }

    /// The affine map from (i, j, k, 1) to (LPS mm, 1).
    pub fn lps_from_voxel(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        let cols = [
            self.i_dir_lps * self.spacing_mm[0],
            self.j_dir_lps * self.spacing_mm[1],
            self.k_dir_lps * self.spacing_mm[2],
        ];
        for (c, col) in cols.iter().enumerate() {
            m.fixed_view_mut::<3, 1>(0, c).copy_from(col);
        }
        m.fixed_view_mut::<3, 1>(0, 3)
            .copy_from(&self.origin_lps_mm);
        m
    }

    /// LPS position (mm) of a (possibly fractional) voxel index.
    pub fn voxel_to_lps(&self, ijk: [f64; 3]) -> Vector3<f64> {
        self.origin_lps_mm
            + self.i_dir_lps * (ijk[0] * self.spacing_mm[0])
            + self.j_dir_lps * (ijk[1] * self.spacing_mm[1])
            + self.k_dir_lps * (ijk[2] * self.spacing_mm[2])
    }

    /// Fractional voxel index of an LPS position (mm). Exact inverse of
    /// [`Self::voxel_to_lps`] for orthonormal axes.
    pub fn lps_to_voxel(&self, p_lps_mm: &Vector3<f64>) -> [f64; 3] {
        let d = p_lps_mm - self.origin_lps_mm;
        [
            d.dot(&self.i_dir_lps) / self.spacing_mm[0],
            d.dot(&self.j_dir_lps) / self.spacing_mm[1],
            d.dot(&self.k_dir_lps) / self.spacing_mm[2],
        ]
    }
}

/// A CT volume in Hounsfield units.
#[derive(Debug, Clone, PartialEq)]
pub struct Volume {
    /// Number of voxels along `i`, `j`, `k` (columns, rows, slices).
    pub dims: [usize; 3],
    /// HU values, index `i + nx * (j + ny * k)`.
    pub hu: Vec<f32>,
    pub geometry: VolumeGeometry,
    /// Series Instance UID (0020,000E), or empty for an in-memory volume.
    pub series_uid: String,
}

impl Volume {
    /// Builds a volume, checking sizes and geometry.
    pub fn new(
        dims: [usize; 3],
        hu: Vec<f32>,
        geometry: VolumeGeometry,
        series_uid: impl Into<String>,
    ) -> Result<Self, VolumeError> {
        if dims.contains(&0) {
            return Err(VolumeError::Empty);
        }
        let expected = dims[0] * dims[1] * dims[2];
        if hu.len() != expected {
            return Err(VolumeError::SizeMismatch {
                expected,
                got: hu.len(),
            });
        }
        geometry.validate()?;
        Ok(Self {
            dims,
            hu,
            geometry,
            series_uid: series_uid.into(),
        })
    }

    /// Linear index of voxel (i, j, k); `None` outside the grid.
    pub fn index(&self, i: usize, j: usize, k: usize) -> Option<usize> {
        (i < self.dims[0] && j < self.dims[1] && k < self.dims[2])
            .then(|| i + self.dims[0] * (j + self.dims[1] * k))
    }

    /// HU at voxel (i, j, k); `None` outside the grid.
    pub fn get(&self, i: usize, j: usize, k: usize) -> Option<f32> {
        self.index(i, j, k).map(|n| self.hu[n])
    }

    /// One slice (`k`) as a row-major `nx * ny` slice of HU values.
    pub fn slice(&self, k: usize) -> Option<&[f32]> {
        let n = self.dims[0] * self.dims[1];
        (k < self.dims[2]).then(|| &self.hu[k * n..(k + 1) * n])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn voxel_lps_round_trip_on_an_oblique_grid() {
        let c = 0.6_f64.cos();
        let s = 0.6_f64.sin();
        let g = VolumeGeometry {
            origin_lps_mm: Vector3::new(-120.0, 35.5, 10.0),
            i_dir_lps: Vector3::new(c, s, 0.0),
            j_dir_lps: Vector3::new(-s, c, 0.0),
            k_dir_lps: Vector3::z(),
            spacing_mm: [0.7, 0.8, 2.5],
        };
        g.validate().unwrap();
        let ijk = [12.25, 40.5, 3.0];
        let p = g.voxel_to_lps(ijk);
        let back = g.lps_to_voxel(&p);
        for a in 0..3 {
            assert!((back[a] - ijk[a]).abs() < 1e-9);
        }
        let h = g.lps_from_voxel() * nalgebra::Vector4::new(ijk[0], ijk[1], ijk[2], 1.0);
        assert!((h.xyz() - p).norm() < 1e-9);
    }

    #[test]
    fn refuses_wrong_sizes_and_sheared_axes() {
        let g = VolumeGeometry::axial(Vector3::zeros(), [1.0, 1.0, 1.0]);
        assert_eq!(
            Volume::new([2, 2, 2], vec![0.0; 7], g.clone(), "").unwrap_err(),
            VolumeError::SizeMismatch {
                expected: 8,
                got: 7
            }
        );
        let mut sheared = g.clone();
        sheared.k_dir_lps = Vector3::new(0.0, 0.2, 1.0).normalize();
        assert_eq!(sheared.validate().unwrap_err(), VolumeError::NotOrthonormal);
        let mut bad = g;
        bad.spacing_mm[2] = 0.0;
        assert!(matches!(bad.validate(), Err(VolumeError::BadSpacing(_))));
    }
}
