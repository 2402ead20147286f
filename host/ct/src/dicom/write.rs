//! Writing a [`Volume`] as a standard CT Image Storage series: one file per
//! slice, explicit VR little endian, signed 16-bit pixels with a rescale to
//! HU, every Type 1 and Type 2 attribute of the CT Image IOD, and UIDs
//! derived from a root and a seed so the same volume and seed give
//! byte-identical files (phantoms and tests are reproducible).

use std::path::{Path, PathBuf};

use dicom_core::{DataElement, PrimitiveValue, Tag, VR};
use dicom_dictionary_std::tags;
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};

use super::error::DicomError;
use super::{CT_IMAGE_STORAGE, EXPLICIT_VR_LITTLE_ENDIAN};
use crate::volume::Volume;

/// What the files say beyond the voxels. Text must be printable ASCII.
#[derive(Debug, Clone, PartialEq)]
pub struct SeriesMeta {
    /// UID root (digits and dots, at most 24 characters). The default
    /// `2.25` makes UUID-derived UIDs (`2.25.<128-bit number>`).
    pub uid_root: String,
    /// Seed of the UIDs: same seed, same UIDs.
    pub seed: u64,
    pub patient_name: String,
    pub patient_id: String,
    pub study_description: String,
    pub series_description: String,
    pub series_number: u32,
    /// Study/series/content date, `YYYYMMDD` (fixed by default: reproducible).
    pub date: String,
    /// Study/series/content time, `HHMMSS`.
    pub time: String,
    pub manufacturer: String,
    /// Patient Position (0018,5100), e.g. `HFS`.
    pub patient_position: String,
    /// `(slope, intercept)`; `None` picks slope 1 when the HU range fits
    /// int16, else the finest slope that covers the range.
    pub rescale: Option<(f64, f64)>,
}

impl Default for SeriesMeta {
    fn default() -> Self {
        Self {
            uid_root: "2.25".into(),
            seed: 1,
            patient_name: "NAVI^PHANTOM".into(),
            patient_id: "NAVI0001".into(),
            study_description: "Navi-Robot CT".into(),
            series_description: "Navi-Robot CT series".into(),
            series_number: 1,
            date: "20260101".into(),
            time: "120000".into(),
            manufacturer: "Navi-Robot".into(),
            patient_position: "HFS".into(),
            rescale: None,
        }
    }
}

/// Formats a number as a DICOM Decimal String (at most 16 characters),
/// keeping as many digits as fit.
pub fn format_ds(x: f64) -> String {
    for prec in (0..=15).rev() {
        let mut s = format!("{x:.prec$}");
        if s.contains('.') {
            while s.ends_with('0') {
                s.pop();
            }
            if s.ends_with('.') {
                s.pop();
            }
        }
        if s == "-0" {
            s = "0".into();
        }
        if s.len() <= 16 {
            return s;
        }
    }
    format!("{x:.8e}")
}

/// SplitMix64 step: the UID hash (no dependency; stable across versions).
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A reproducible UID: `root.<number from (seed, role, index)>`.
pub fn make_uid(root: &str, seed: u64, role: &str, index: u32) -> Result<String, DicomError> {
    if root.is_empty()
        || root.len() > 24
        || !root.bytes().all(|b| b.is_ascii_digit() || b == b'.')
        || root.starts_with('.')
        || root.ends_with('.')
        || root.contains("..")
    {
        return Err(DicomError::BadMeta {
            field: "uid_root",
            reason: format!("{root:?} is not 1..=24 characters of digits and dots"),
        });
    }
    let mut h = mix(seed);
    for b in role.bytes() {
        h = mix(h ^ u64::from(b));
    }
    h = mix(h ^ u64::from(index));
    let lo = mix(h ^ 0x5555);
    // Top bit clear keeps the number under 39 digits; never zero-led.
    let n = ((u128::from(h) << 64) | u128::from(lo)) >> 1 | 1;
    Ok(format!("{root}.{n}"))
}

fn check_text(field: &'static str, s: &str, max: usize) -> Result<(), DicomError> {
    if s.len() > max || !s.bytes().all(|b| (0x20..0x7f).contains(&b) && b != b'\\') {
        return Err(DicomError::BadMeta {
            field,
            reason: format!("{s:?} must be at most {max} printable ASCII characters without '\\'"),
        });
    }
    Ok(())
}

/// The rescale (slope, intercept) and whether every HU value fits int16.
fn choose_rescale(volume: &Volume, meta: &SeriesMeta) -> Result<(f64, f64), DicomError> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for &v in &volume.hu {
        if !v.is_finite() {
            return Err(DicomError::Write {
                reason: format!("HU value {v} is not finite"),
            });
        }
        lo = lo.min(f64::from(v));
        hi = hi.max(f64::from(v));
    }
    let (slope, intercept) = match meta.rescale {
        Some((s, i)) => {
            if !(s.is_finite() && s > 0.0 && i.is_finite()) {
                return Err(DicomError::BadMeta {
                    field: "rescale",
                    reason: format!("slope {s} must be finite and positive, intercept {i} finite"),
                });
            }
            (s, i)
        }
        None if lo >= -32768.0 && hi <= 32767.0 => (1.0, 0.0),
        None => ((hi - lo) / 65_000.0, ((hi + lo) / 2.0).round()),
    };
    // Use exactly what the file will say, so quantisation matches the reader.
    let slope: f64 = format_ds(slope).parse().unwrap_or(slope);
    let intercept: f64 = format_ds(intercept).parse().unwrap_or(intercept);
    for v in [lo, hi] {
        let q = ((v - intercept) / slope).round();
        if !(-32768.0..=32767.0).contains(&q) {
            return Err(DicomError::Write {
                reason: format!(
                    "HU {v} does not fit int16 with slope {slope} and intercept {intercept}"
                ),
            });
        }
    }
    Ok((slope, intercept))
}

fn put_str(obj: &mut InMemDicomObject, tag: Tag, vr: VR, value: &str) {
    obj.put(DataElement::new(tag, vr, PrimitiveValue::from(value)));
}

fn put_ds(obj: &mut InMemDicomObject, tag: Tag, values: &[f64]) {
    let s: Vec<String> = values.iter().map(|v| format_ds(*v)).collect();
    put_str(obj, tag, VR::DS, &s.join("\\"));
}

fn put_us(obj: &mut InMemDicomObject, tag: Tag, value: u16) {
    obj.put(DataElement::new(tag, VR::US, PrimitiveValue::from(value)));
}

/// Writes `volume` as one CT Image Storage file per slice into `out_dir`
/// (created if missing; files `CT0001.dcm` ... overwritten) and returns their
/// paths in `k` order. Any orientation, oblique included. The reader returns
/// `k` along row x column direction: a left-handed volume (k opposite to
/// i x j) comes back with `k` reversed, the same voxels in space.
pub fn write_series(
    volume: &Volume,
    out_dir: &Path,
    meta: &SeriesMeta,
) -> Result<Vec<PathBuf>, DicomError> {
    let [nx, ny, nz] = volume.dims;
    if nx == 0 || ny == 0 || nz == 0 || volume.hu.len() != nx * ny * nz {
        return Err(DicomError::Write {
            reason: format!(
                "volume dims {:?} do not match its {} voxels",
                volume.dims,
                volume.hu.len()
            ),
        });
    }
    if nx > 65535 || ny > 65535 || nz > 99_999 {
        return Err(DicomError::Write {
            reason: format!("volume dims {:?} exceed 65535x65535x99999", volume.dims),
        });
    }
    let g = &volume.geometry;
    g.validate().map_err(|e| DicomError::Write {
        reason: e.to_string(),
    })?;
    for (field, s, max) in [
        ("patient_name", &meta.patient_name, 64),
        ("patient_id", &meta.patient_id, 64),
        ("study_description", &meta.study_description, 64),
        ("series_description", &meta.series_description, 64),
        ("manufacturer", &meta.manufacturer, 64),
        ("patient_position", &meta.patient_position, 16),
    ] {
        check_text(field, s, max)?;
    }
    if meta.date.len() != 8 || !meta.date.bytes().all(|b| b.is_ascii_digit()) {
        return Err(DicomError::BadMeta {
            field: "date",
            reason: format!("{:?} is not YYYYMMDD", meta.date),
        });
    }
    if meta.time.len() != 6 || !meta.time.bytes().all(|b| b.is_ascii_digit()) {
        return Err(DicomError::BadMeta {
            field: "time",
            reason: format!("{:?} is not HHMMSS", meta.time),
        });
    }
    let (slope, intercept) = choose_rescale(volume, meta)?;
    let root = &meta.uid_root;
    let study_uid = make_uid(root, meta.seed, "study", 0)?;
    let series_uid = make_uid(root, meta.seed, "series", 0)?;
    let frame_uid = make_uid(root, meta.seed, "frame-of-reference", 0)?;
    std::fs::create_dir_all(out_dir).map_err(|e| DicomError::Io {
        path: out_dir.to_path_buf(),
        reason: e.to_string(),
    })?;
    let normal = g.i_dir_lps.cross(&g.j_dir_lps);
    let iop = [
        g.i_dir_lps.x,
        g.i_dir_lps.y,
        g.i_dir_lps.z,
        g.j_dir_lps.x,
        g.j_dir_lps.y,
        g.j_dir_lps.z,
    ];
    let mut paths = Vec::with_capacity(nz);
    for k in 0..nz {
        let sop_uid = make_uid(root, meta.seed, "instance", k as u32)?;
        let ipp = g.voxel_to_lps([0.0, 0.0, k as f64]);
        let mut o = InMemDicomObject::new_empty();
        // SOP Common
        put_str(
            &mut o,
            tags::IMAGE_TYPE,
            VR::CS,
            "DERIVED\\SECONDARY\\AXIAL",
        );
        put_str(&mut o, tags::SOP_CLASS_UID, VR::UI, CT_IMAGE_STORAGE);
        put_str(&mut o, tags::SOP_INSTANCE_UID, VR::UI, &sop_uid);
        // General Study / Series / Image dates
        put_str(&mut o, tags::STUDY_DATE, VR::DA, &meta.date);
        put_str(&mut o, tags::SERIES_DATE, VR::DA, &meta.date);
        put_str(&mut o, tags::CONTENT_DATE, VR::DA, &meta.date);
        put_str(&mut o, tags::STUDY_TIME, VR::TM, &meta.time);
        put_str(&mut o, tags::SERIES_TIME, VR::TM, &meta.time);
        put_str(&mut o, tags::CONTENT_TIME, VR::TM, &meta.time);
        put_str(&mut o, tags::ACCESSION_NUMBER, VR::SH, "");
        put_str(&mut o, tags::MODALITY, VR::CS, "CT");
        // Type 2C (paired body parts); empty: not a paired structure.
        put_str(&mut o, tags::LATERALITY, VR::CS, "");
        put_str(&mut o, tags::MANUFACTURER, VR::LO, &meta.manufacturer);
        put_str(&mut o, tags::REFERRING_PHYSICIAN_NAME, VR::PN, "");
        put_str(
            &mut o,
            tags::STUDY_DESCRIPTION,
            VR::LO,
            &meta.study_description,
        );
        put_str(
            &mut o,
            tags::SERIES_DESCRIPTION,
            VR::LO,
            &meta.series_description,
        );
        // Patient
        put_str(&mut o, tags::PATIENT_NAME, VR::PN, &meta.patient_name);
        put_str(&mut o, tags::PATIENT_ID, VR::LO, &meta.patient_id);
        put_str(&mut o, tags::PATIENT_BIRTH_DATE, VR::DA, "");
        put_str(&mut o, tags::PATIENT_SEX, VR::CS, "");
        // CT Image / acquisition
        put_str(&mut o, tags::KVP, VR::DS, "");
        put_ds(&mut o, tags::SLICE_THICKNESS, &[g.spacing_mm[2]]);
        put_str(
            &mut o,
            tags::PATIENT_POSITION,
            VR::CS,
            &meta.patient_position,
        );
        // Relationship and Image Plane
        put_str(&mut o, tags::STUDY_INSTANCE_UID, VR::UI, &study_uid);
        put_str(&mut o, tags::SERIES_INSTANCE_UID, VR::UI, &series_uid);
        put_str(&mut o, tags::STUDY_ID, VR::SH, "1");
        put_str(
            &mut o,
            tags::SERIES_NUMBER,
            VR::IS,
            &meta.series_number.to_string(),
        );
        put_str(&mut o, tags::ACQUISITION_NUMBER, VR::IS, "1");
        put_str(&mut o, tags::INSTANCE_NUMBER, VR::IS, &(k + 1).to_string());
        put_ds(&mut o, tags::IMAGE_POSITION_PATIENT, &[ipp.x, ipp.y, ipp.z]);
        put_ds(&mut o, tags::IMAGE_ORIENTATION_PATIENT, &iop);
        put_str(&mut o, tags::FRAME_OF_REFERENCE_UID, VR::UI, &frame_uid);
        put_str(&mut o, tags::POSITION_REFERENCE_INDICATOR, VR::LO, "");
        put_ds(&mut o, tags::SLICE_LOCATION, &[ipp.dot(&normal)]);
        // Image Pixel
        put_us(&mut o, tags::SAMPLES_PER_PIXEL, 1);
        put_str(
            &mut o,
            tags::PHOTOMETRIC_INTERPRETATION,
            VR::CS,
            "MONOCHROME2",
        );
        put_us(&mut o, tags::ROWS, ny as u16);
        put_us(&mut o, tags::COLUMNS, nx as u16);
        // Pixel Spacing is [row spacing (along j), column spacing (along i)].
        put_ds(
            &mut o,
            tags::PIXEL_SPACING,
            &[g.spacing_mm[1], g.spacing_mm[0]],
        );
        put_us(&mut o, tags::BITS_ALLOCATED, 16);
        put_us(&mut o, tags::BITS_STORED, 16);
        put_us(&mut o, tags::HIGH_BIT, 15);
        put_us(&mut o, tags::PIXEL_REPRESENTATION, 1);
        put_ds(&mut o, tags::RESCALE_INTERCEPT, &[intercept]);
        put_ds(&mut o, tags::RESCALE_SLOPE, &[slope]);
        put_str(&mut o, tags::RESCALE_TYPE, VR::LO, "HU");
        let n = nx * ny;
        let px: Vec<u16> = volume.hu[k * n..(k + 1) * n]
            .iter()
            .map(|&v| {
                let q = ((f64::from(v) - intercept) / slope)
                    .round()
                    .clamp(-32768.0, 32767.0) as i16;
                q as u16
            })
            .collect();
        o.put(DataElement::new(
            tags::PIXEL_DATA,
            VR::OW,
            PrimitiveValue::U16(px.into()),
        ));
        let file = o
            .with_meta(
                FileMetaTableBuilder::new()
                    .media_storage_sop_class_uid(CT_IMAGE_STORAGE)
                    .media_storage_sop_instance_uid(&sop_uid)
                    .transfer_syntax(EXPLICIT_VR_LITTLE_ENDIAN)
                    .implementation_version_name("NAVI_CT"),
            )
            .map_err(|e| DicomError::Write {
                reason: e.to_string(),
            })?;
        let path = out_dir.join(format!("CT{:04}.dcm", k + 1));
        file.write_to_file(&path).map_err(|e| DicomError::Io {
            path: path.clone(),
            reason: e.to_string(),
        })?;
        paths.push(path);
    }
    Ok(paths)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decimal_strings_fit_sixteen_characters() {
        for (x, want) in [
            (0.0, "0"),
            (-0.0, "0"),
            (1.5, "1.5"),
            (-120.0, "-120"),
            (0.825_335_614_909_678_3, "0.82533561490968"),
            (-1e-17, "0"),
        ] {
            assert_eq!(format_ds(x), want);
        }
        for x in [1e20, -123_456.789_012_345_6, 3.0e-9] {
            let s = format_ds(x);
            assert!(s.len() <= 16, "{s}");
            let back: f64 = s.parse().unwrap();
            assert!((back - x).abs() <= x.abs() * 1e-6 + 1e-9, "{x} -> {s}");
        }
    }

    #[test]
    fn uids_are_reproducible_distinct_and_valid() {
        let a = make_uid("2.25", 7, "instance", 3).unwrap();
        assert_eq!(a, make_uid("2.25", 7, "instance", 3).unwrap());
        assert_ne!(a, make_uid("2.25", 8, "instance", 3).unwrap());
        assert_ne!(a, make_uid("2.25", 7, "instance", 4).unwrap());
        assert_ne!(a, make_uid("2.25", 7, "series", 3).unwrap());
        let long = make_uid("1.2.826.0.1.3680043.1234", u64::MAX, "x", u32::MAX).unwrap();
        assert!(long.len() <= 64, "{long}");
        assert!(!long.split('.').any(|c| c.len() > 1 && c.starts_with('0')));
        assert!(make_uid("1..2", 1, "x", 0).is_err());
        assert!(make_uid("1.2.a", 1, "x", 0).is_err());
    }
}
