//! The CT view of `navi web`: one loaded series ([`navi_ct::Volume`]), its
//! detected skin markers, and its axial, sagittal and coronal slices
//! rendered here as windowed 8-bit PNGs, so the page only draws overlays
//! (markers, entry, target, path) and turns clicks into voxel indices.
//!
//! Loading is behind one function, [`load`]: a synthetic phantom
//! (`--phantom SEED`, [`navi_ct::phantom::generate`]) or a DICOM directory
//! (`--ct DIR`), which needs the DICOM loader of navi-ct.

use std::path::PathBuf;

use nalgebra::Vector3;
use navi_ct::markers::{find_markers, MarkerParams};
use navi_ct::phantom::{generate, Orientation, PhantomSpec};
use navi_ct::Volume;
use serde_json::{json, Value};

/// Default display window (soft tissue and the markers apart), HU.
pub const WINDOW_LEVEL_HU: f32 = 100.0;
pub const WINDOW_WIDTH_HU: f32 = 1200.0;
/// Marker diameter the detector looks for when none is given, mm.
pub const DEFAULT_MARKER_DIAMETER_MM: f64 = 12.0;

/// Where the series comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum CtSource {
    /// A synthetic phantom with this seed (a grid small enough to generate
    /// in a few seconds).
    Phantom { seed: u64 },
    /// A directory of DICOM files (one series).
    Dir(PathBuf),
}

/// A loaded series and what was found in it.
#[derive(Debug, Clone)]
pub struct CtView {
    pub volume: Volume,
    /// Detected marker centres, LPS mm.
    pub markers_lps_mm: Vec<Vector3<f64>>,
    pub marker_diameter_mm: f64,
    /// Where it came from, for the page.
    pub source: String,
}

/// The three slice orientations.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SliceView {
    /// Fixed k; image columns i, rows j.
    Axial,
    /// Fixed i; columns j, rows k (last k at the top).
    Sagittal,
    /// Fixed j; columns i, rows k (last k at the top).
    Coronal,
}

impl SliceView {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "axial" => Some(Self::Axial),
            "sagittal" => Some(Self::Sagittal),
            "coronal" => Some(Self::Coronal),
            _ => None,
        }
    }
    /// The voxel axis held fixed.
    pub fn fixed_axis(self) -> usize {
        match self {
            Self::Axial => 2,
            Self::Sagittal => 0,
            Self::Coronal => 1,
        }
    }
}

/// Loads the series of `source` and finds its markers. The one place to
/// swap in another loader (the DICOM one: `navi_ct::dicom::load_series`).
pub fn load(source: &CtSource, marker_diameter_mm: f64) -> Result<CtView, String> {
    let (volume, name) = match source {
        CtSource::Phantom { seed } => {
            // 160 x 160 x 48 at 1.25 x 1.25 x 2.5 mm: the default phantom's
            // field of view at a grid that generates quickly.
            let mut spec =
                PhantomSpec::for_grid([160, 160, 48], [1.25, 1.25, 2.5], Orientation::Axial);
            spec.seed = *seed;
            spec.supersampling = 2;
            let (v, _truth) =
                generate(&spec).map_err(|e| format!("cannot generate the phantom: {e}"))?;
            (v, format!("phantom seed {seed}"))
        }
        CtSource::Dir(dir) => {
            let v = navi_ct::dicom::load_series(dir, None)
                .map_err(|e| format!("cannot load the CT series in {}: {e}", dir.display()))?;
            let label = format!("{} ({})", dir.display(), v.series_uid);
            (v, label)
        }
    };
    let markers = find_markers(&volume, &MarkerParams::new(marker_diameter_mm))
        .map_err(|e| format!("marker detection failed: {e}"))?;
    Ok(CtView {
        markers_lps_mm: markers.iter().map(|m| m.center_lps_mm).collect(),
        marker_diameter_mm,
        volume,
        source: name,
    })
}

fn v3(v: &Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

impl CtView {
    /// Voxel index (fractional) of an LPS point.
    pub fn ijk(&self, p_lps_mm: &Vector3<f64>) -> [f64; 3] {
        self.volume.geometry.lps_to_voxel(p_lps_mm)
    }

    /// LPS point of a voxel index; refuses indices outside the volume.
    pub fn lps(&self, ijk: [f64; 3]) -> Result<Vector3<f64>, String> {
        for (a, (&v, &n)) in ijk.iter().zip(&self.volume.dims).enumerate() {
            if !v.is_finite() || v < -0.5 || v > n as f64 - 0.5 {
                return Err(format!(
                    "voxel index {v} on axis {a} is outside the series (0..{})",
                    n - 1
                ));
            }
        }
        Ok(self.volume.geometry.voxel_to_lps(ijk))
    }

    /// What the page needs to draw the views: grid, spacing, markers.
    pub fn info(&self) -> Value {
        let g = &self.volume.geometry;
        json!({
            "source": self.source,
            "series_uid": self.volume.series_uid,
            "dims": self.volume.dims,
            "spacing_mm": g.spacing_mm,
            "window": {"level_hu": WINDOW_LEVEL_HU, "width_hu": WINDOW_WIDTH_HU},
            "marker_diameter_mm": self.marker_diameter_mm,
            "markers": self.markers_lps_mm.iter().map(|m| json!({
                "lps_mm": v3(m), "ijk": self.ijk(m),
            })).collect::<Vec<_>>(),
        })
    }

    /// Width and height (pixels) of one view's image.
    pub fn image_size(&self, view: SliceView) -> (usize, usize) {
        let [ni, nj, nk] = self.volume.dims;
        match view {
            SliceView::Axial => (ni, nj),
            SliceView::Sagittal => (nj, nk),
            SliceView::Coronal => (ni, nk),
        }
    }

    /// One slice as a grey 8-bit PNG, windowed at `level`/`width` HU.
    pub fn slice_png(
        &self,
        view: SliceView,
        index: usize,
        level_hu: f32,
        width_hu: f32,
    ) -> Result<Vec<u8>, String> {
        let n = self.volume.dims[view.fixed_axis()];
        if index >= n {
            return Err(format!(
                "slice {index} is outside the series (0..{})",
                n - 1
            ));
        }
        if !(width_hu.is_finite() && width_hu > 0.0 && level_hu.is_finite()) {
            return Err("window width must be a positive number of HU".into());
        }
        let (w, h) = self.image_size(view);
        let nk = self.volume.dims[2];
        let lo = level_hu - width_hu / 2.0;
        let mut pixels = Vec::with_capacity(w * h);
        for row in 0..h {
            for col in 0..w {
                let (i, j, k) = match view {
                    SliceView::Axial => (col, row, index),
                    SliceView::Sagittal => (index, col, nk - 1 - row),
                    SliceView::Coronal => (col, index, nk - 1 - row),
                };
                let hu = self.volume.get(i, j, k).unwrap_or(-1000.0);
                let g = ((hu - lo) / width_hu * 255.0).clamp(0.0, 255.0);
                pixels.push(g as u8);
            }
        }
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, w as u32, h as u32);
            enc.set_color(png::ColorType::Grayscale);
            enc.set_depth(png::BitDepth::Eight);
            let mut writer = enc.write_header().map_err(|e| e.to_string())?;
            writer
                .write_image_data(&pixels)
                .map_err(|e| e.to_string())?;
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phantom_loads_with_its_markers_and_slices_encode() {
        let v = load(&CtSource::Phantom { seed: 3 }, DEFAULT_MARKER_DIAMETER_MM).unwrap();
        assert_eq!(v.markers_lps_mm.len(), 4, "the phantom's four markers");
        let png = v.slice_png(SliceView::Sagittal, 80, 100.0, 1200.0).unwrap();
        assert!(png.starts_with(b"\x89PNG"));
        assert!(v.slice_png(SliceView::Axial, 48, 100.0, 1200.0).is_err());
        assert!(v.slice_png(SliceView::Axial, 0, 100.0, 0.0).is_err());
        // Voxel <-> LPS round trip, and indices outside refused.
        let p = v.lps([10.0, 20.0, 5.0]).unwrap();
        let ijk = v.ijk(&p);
        assert!((ijk[1] - 20.0).abs() < 1e-9);
        assert!(v.lps([10.0, 200.0, 5.0]).is_err());
        assert!(v.lps([f64::NAN, 0.0, 0.0]).is_err());
    }

    #[test]
    fn a_dicom_dir_that_is_not_one_is_refused_with_the_reason() {
        let e = load(&CtSource::Dir("/nonexistent".into()), 12.0).unwrap_err();
        assert!(
            e.contains("cannot load the CT series in /nonexistent"),
            "{e}"
        );
    }

    #[test]
    fn a_dicom_series_loads_into_the_view() {
        let mut spec = navi_ct::phantom::PhantomSpec::for_grid(
            [96, 96, 40],
            [1.5, 1.5, 2.5],
            navi_ct::phantom::Orientation::Axial,
        );
        spec.seed = 3;
        let (volume, truth) = navi_ct::phantom::generate(&spec).unwrap();
        let dir = std::env::temp_dir().join(format!("navi-web-ct-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        navi_ct::dicom::write_series(&volume, &dir, &navi_ct::dicom::SeriesMeta::default())
            .unwrap();
        let view = load(&CtSource::Dir(dir.clone()), spec.marker_diameter_mm).unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        assert_eq!(view.volume.dims, volume.dims);
        assert_eq!(view.markers_lps_mm.len(), truth.markers.len());
    }
}
