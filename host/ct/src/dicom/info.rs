//! What a DICOM folder holds, for `navi ct info`: the series found and,
//! for the chosen one, dimensions, spacing, orientation, HU range and
//! transfer syntaxes. Serialisable (`--json`) and printable as text.

use std::fmt;
use std::path::{Path, PathBuf};

use super::error::{DicomError, SeriesSummary};
use super::load::{load_series_report, scan_folder};

/// A transfer syntax, `uid` and name.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TransferSyntaxInfo {
    pub uid: String,
    pub name: String,
}

/// The loaded series of [`FolderInfo`].
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LoadedInfo {
    pub series_uid: String,
    pub description: String,
    /// Voxels along i (columns), j (rows), k (slices).
    pub dims: [usize; 3],
    pub spacing_mm: [f64; 3],
    pub origin_lps_mm: [f64; 3],
    pub i_dir_lps: [f64; 3],
    pub j_dir_lps: [f64; 3],
    pub k_dir_lps: [f64; 3],
    /// Whether the axes are the patient axes (identity orientation, 1e-6).
    pub axial: bool,
    pub hu_min: f32,
    pub hu_max: f32,
    pub transfer_syntaxes: Vec<TransferSyntaxInfo>,
}

/// What `navi ct info` reports.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FolderInfo {
    pub dir: PathBuf,
    pub series: Vec<SeriesSummary>,
    pub skipped_non_dicom: usize,
    /// `None` when the folder holds several series and none was chosen.
    pub loaded: Option<LoadedInfo>,
}

fn arr(v: &nalgebra::Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

/// Scans `dir` and loads the chosen series (the only one, or `series_uid`).
/// Several series and no choice is not an error here: `loaded` is `None`.
pub fn folder_info(dir: &Path, series_uid: Option<&str>) -> Result<FolderInfo, DicomError> {
    let scan = scan_folder(dir)?;
    let mut info = FolderInfo {
        dir: dir.to_path_buf(),
        series: scan.series,
        skipped_non_dicom: scan.skipped_non_dicom,
        loaded: None,
    };
    if series_uid.is_none() && info.series.len() > 1 {
        return Ok(info);
    }
    let l = load_series_report(dir, series_uid)?;
    let g = &l.volume.geometry;
    let (lo, hi) = l
        .volume
        .hu
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(*v), hi.max(*v))
        });
    let axial = (g.i_dir_lps - nalgebra::Vector3::x()).norm() < 1e-6
        && (g.j_dir_lps - nalgebra::Vector3::y()).norm() < 1e-6;
    info.loaded = Some(LoadedInfo {
        series_uid: l.volume.series_uid.clone(),
        description: l.description.clone(),
        dims: l.volume.dims,
        spacing_mm: g.spacing_mm,
        origin_lps_mm: arr(&g.origin_lps_mm),
        i_dir_lps: arr(&g.i_dir_lps),
        j_dir_lps: arr(&g.j_dir_lps),
        k_dir_lps: arr(&g.k_dir_lps),
        axial,
        hu_min: lo,
        hu_max: hi,
        transfer_syntaxes: l
            .transfer_syntaxes
            .iter()
            .map(|(uid, name)| TransferSyntaxInfo {
                uid: uid.clone(),
                name: name.clone(),
            })
            .collect(),
    });
    Ok(info)
}

fn v3(v: &[f64; 3]) -> String {
    format!("[{:.6}, {:.6}, {:.6}]", v[0], v[1], v[2])
}

impl fmt::Display for FolderInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{}: {} series, {} non-DICOM files skipped",
            self.dir.display(),
            self.series.len(),
            self.skipped_non_dicom
        )?;
        for s in &self.series {
            writeln!(
                f,
                "  series {} {} {:?}: {} files",
                s.series_uid, s.modality, s.description, s.slices
            )?;
        }
        let Some(l) = &self.loaded else {
            return writeln!(f, "several series: choose one with --series UID");
        };
        writeln!(f, "loaded {} {:?}", l.series_uid, l.description)?;
        writeln!(
            f,
            "  dims {} x {} x {} voxels (columns x rows x slices)",
            l.dims[0], l.dims[1], l.dims[2]
        )?;
        writeln!(f, "  spacing {} mm (i, j, k)", v3(&l.spacing_mm))?;
        writeln!(
            f,
            "  origin {} mm LPS (centre of voxel 0,0,0)",
            v3(&l.origin_lps_mm)
        )?;
        writeln!(
            f,
            "  orientation i {} j {} k {}{}",
            v3(&l.i_dir_lps),
            v3(&l.j_dir_lps),
            v3(&l.k_dir_lps),
            if l.axial { " (axial)" } else { " (oblique)" }
        )?;
        writeln!(f, "  HU {} .. {}", l.hu_min, l.hu_max)?;
        for ts in &l.transfer_syntaxes {
            writeln!(f, "  transfer syntax {} ({})", ts.name, ts.uid)?;
        }
        Ok(())
    }
}
