//! The loader against series written by our own writer, intact and broken
//! on purpose: shuffled, junk mixed in, two series, a missing slice, uneven
//! spacing, tilt, truncation, VR UN geometry, mixed sizes, Enhanced CT, an
//! undecodable transfer syntax; and random byte mutations (no panic).

use std::path::{Path, PathBuf};

use dicom_core::{DataElement, PrimitiveValue, VR};
use dicom_dictionary_std::tags;
use dicom_object::{open_file, FileMetaTableBuilder};
use nalgebra::Vector3;
use navi_ct::dicom::{load_series, load_series_report, write_series, DicomError, SeriesMeta};
use navi_ct::{Volume, VolumeGeometry};

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("navi-ct-own-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A small volume with a recognisable, non-integer HU pattern.
fn volume(geometry: VolumeGeometry) -> Volume {
    let dims = [16, 12, 6];
    let mut hu = Vec::new();
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                hu.push(-1000.0 + 37.3 * i as f32 + 11.1 * (j * k) as f32 + 0.25 * k as f32);
            }
        }
    }
    Volume::new(dims, hu, geometry, "").unwrap()
}

fn axial() -> VolumeGeometry {
    VolumeGeometry::axial(Vector3::new(-120.5, 35.25, -80.0), [0.7, 0.8, 2.5])
}

fn oblique() -> VolumeGeometry {
    let i = Vector3::new(0.8, 0.36, 0.48).normalize();
    let j = Vector3::new(-0.6, 0.48, 0.64);
    let j = (j - i * i.dot(&j)).normalize();
    VolumeGeometry {
        origin_lps_mm: Vector3::new(10.0, -20.0, 33.3),
        i_dir_lps: i,
        j_dir_lps: j,
        k_dir_lps: i.cross(&j),
        spacing_mm: [0.9, 0.6, 1.25],
    }
}

fn assert_same(a: &Volume, b: &Volume, slope: f32) {
    assert_eq!(a.dims, b.dims);
    let (ga, gb) = (&a.geometry, &b.geometry);
    assert!(
        (ga.origin_lps_mm - gb.origin_lps_mm).norm() < 1e-9,
        "{ga:?} vs {gb:?}"
    );
    for (x, y) in [
        (ga.i_dir_lps, gb.i_dir_lps),
        (ga.j_dir_lps, gb.j_dir_lps),
        (ga.k_dir_lps, gb.k_dir_lps),
    ] {
        assert!((x - y).norm() < 1e-9, "{x:?} vs {y:?}");
    }
    for n in 0..3 {
        assert!((ga.spacing_mm[n] - gb.spacing_mm[n]).abs() < 1e-9);
    }
    let worst =
        a.hu.iter()
            .zip(&b.hu)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
    assert!(worst <= slope / 2.0 + 1e-3, "HU differ by {worst}");
}

fn edit(path: &Path, f: impl FnOnce(&mut dicom_object::DefaultDicomObject)) {
    let mut obj = open_file(path).unwrap();
    f(&mut obj);
    obj.write_to_file(path).unwrap();
}

fn set_ds(path: &Path, tag: dicom_core::Tag, value: &str) {
    edit(path, |o| {
        o.put(DataElement::new(tag, VR::DS, PrimitiveValue::from(value)));
    });
}

#[test]
fn axial_and_oblique_series_round_trip_exactly() {
    for (name, g) in [("axial", axial()), ("oblique", oblique())] {
        let dir = scratch(name);
        let v = volume(g);
        let files = write_series(&v, &dir, &SeriesMeta::default()).unwrap();
        assert_eq!(files.len(), 6);
        let back = load_series(&dir, None).unwrap();
        assert_same(&v, &back, 1.0);
        assert!(back.series_uid.starts_with("2.25."));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

#[test]
fn writer_is_reproducible_and_rescales_wide_ranges() {
    let (a, b) = (scratch("rep-a"), scratch("rep-b"));
    let mut v = volume(axial());
    v.hu[5] = 60_000.0; // outside int16: a slope > 1 is needed
    let meta = SeriesMeta {
        seed: 42,
        ..SeriesMeta::default()
    };
    let fa = write_series(&v, &a, &meta).unwrap();
    let fb = write_series(&v, &b, &meta).unwrap();
    for (x, y) in fa.iter().zip(&fb) {
        assert_eq!(std::fs::read(x).unwrap(), std::fs::read(y).unwrap());
    }
    let back = load_series(&a, None).unwrap();
    let slope = (60_000.0 - (-1000.0)) / 65_000.0;
    assert_same(&v, &back, slope);
    std::fs::remove_dir_all(&a).unwrap();
    std::fs::remove_dir_all(&b).unwrap();
}

#[test]
fn shuffled_names_and_junk_files_load_and_are_counted() {
    let dir = scratch("shuffle");
    let v = volume(oblique());
    let files = write_series(&v, &dir, &SeriesMeta::default()).unwrap();
    // Names in an order unrelated to the slice order.
    for (n, f) in files.iter().enumerate() {
        std::fs::rename(f, dir.join(format!("x{}", (n * 7919) % 13))).unwrap();
    }
    std::fs::write(dir.join("README.txt"), "not dicom").unwrap();
    std::fs::write(dir.join("empty"), b"").unwrap();
    std::fs::write(dir.join("short.dcm"), [0u8; 100]).unwrap();
    std::fs::create_dir(dir.join("subdir")).unwrap();
    let l = load_series_report(&dir, None).unwrap();
    assert_eq!(l.skipped_non_dicom, 3);
    assert_eq!(
        l.transfer_syntaxes,
        vec![(
            "1.2.840.10008.1.2.1".into(),
            "Explicit VR Little Endian".into()
        )]
    );
    assert_same(&v, &l.volume, 1.0);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn two_series_are_listed_then_chosen() {
    let dir = scratch("two");
    let a = volume(axial());
    let b = volume(oblique());
    write_series(&a, &dir.join("a"), &SeriesMeta::default()).unwrap();
    let meta_b = SeriesMeta {
        seed: 2,
        series_description: "second".into(),
        ..SeriesMeta::default()
    };
    write_series(&b, &dir.join("b"), &meta_b).unwrap();
    // Flatten both into one folder.
    for sub in ["a", "b"] {
        for f in std::fs::read_dir(dir.join(sub)).unwrap() {
            let f = f.unwrap().path();
            let name = format!("{sub}-{}", f.file_name().unwrap().to_string_lossy());
            std::fs::rename(&f, dir.join(name)).unwrap();
        }
    }
    let err = load_series(&dir, None).unwrap_err();
    let DicomError::SeveralSeries { series } = &err else {
        panic!("{err}")
    };
    assert_eq!(series.len(), 2);
    assert!(series.iter().all(|s| s.slices == 6 && s.modality == "CT"));
    let second = series.iter().find(|s| s.description == "second").unwrap();
    let msg = err.to_string();
    assert!(
        msg.contains(&second.series_uid) && msg.contains("--series"),
        "{msg}"
    );
    let got = load_series(&dir, Some(&second.series_uid)).unwrap();
    assert_same(&b, &got, 1.0);
    assert!(matches!(
        load_series(&dir, Some("1.2.3")),
        Err(DicomError::SeriesNotFound { .. })
    ));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Writes the axial series, breaks it with `f`, returns the load error.
fn broken(name: &str, f: impl FnOnce(&[PathBuf])) -> DicomError {
    let dir = scratch(name);
    let files = write_series(&volume(axial()), &dir, &SeriesMeta::default()).unwrap();
    f(&files);
    let e = load_series(&dir, None).unwrap_err();
    std::fs::remove_dir_all(&dir).unwrap();
    e
}

#[test]
fn a_missing_slice_is_refused_with_its_position() {
    let e = broken("missing", |f| std::fs::remove_file(&f[2]).unwrap());
    let DicomError::MissingSlices {
        after_position_mm,
        missing,
        spacing_mm,
        ..
    } = e
    else {
        panic!("{e}")
    };
    assert_eq!(missing, 1);
    assert!((after_position_mm - (-80.0 + 2.5)).abs() < 1e-9);
    assert!((spacing_mm - 2.5).abs() < 1e-9);
}

#[test]
fn uneven_spacing_is_refused_with_the_gaps() {
    let e = broken("uneven", |f| {
        set_ds(&f[3], tags::IMAGE_POSITION_PATIENT, "-120.5\\35.25\\-72.0")
    });
    let DicomError::UnevenSpacing { gaps_mm } = &e else {
        panic!("{e}")
    };
    assert!(
        gaps_mm.contains(&2.5) && gaps_mm.contains(&3.0),
        "{gaps_mm:?}"
    );
}

#[test]
fn gantry_tilt_is_refused() {
    let e = broken("tilt", |f| {
        for (k, p) in f.iter().enumerate() {
            // y shifts 0.5 mm per 2.5 mm slice: 11.3 degrees.
            let y = 35.25 + 0.5 * k as f64;
            let z = -80.0 + 2.5 * k as f64;
            set_ds(
                p,
                tags::IMAGE_POSITION_PATIENT,
                &format!("-120.5\\{y}\\{z}"),
            );
        }
    });
    let DicomError::GantryTilt { angle_deg } = e else {
        panic!("{e}")
    };
    assert!((angle_deg - 0.2_f64.atan().to_degrees()).abs() < 1e-6);
}

#[test]
fn a_duplicate_slice_is_refused() {
    let e = broken("dup", |f| {
        std::fs::copy(&f[1], f[1].with_extension("copy")).unwrap();
    });
    assert!(matches!(e, DicomError::DuplicateSlice { .. }), "{e}");
}

#[test]
fn a_truncated_file_is_refused_naming_it() {
    let e = broken("trunc", |f| {
        let bytes = std::fs::read(&f[4]).unwrap();
        std::fs::write(&f[4], &bytes[..bytes.len() - 100]).unwrap();
    });
    match &e {
        DicomError::Malformed { path, .. } | DicomError::PixelData { path, .. } => {
            assert!(path.ends_with("CT0005.dcm"), "{e}")
        }
        _ => panic!("{e}"),
    }
    let e = broken("trunc-head", |f| {
        let bytes = std::fs::read(&f[0]).unwrap();
        std::fs::write(&f[0], &bytes[..400]).unwrap();
    });
    assert!(matches!(e, DicomError::Malformed { .. }), "{e}");
}

#[test]
fn geometry_with_vr_un_is_refused_not_misread() {
    for (tag, what) in [
        (tags::IMAGE_POSITION_PATIENT, "Image Position"),
        (tags::PIXEL_SPACING, "Pixel Spacing"),
        (tags::IMAGE_ORIENTATION_PATIENT, "Image Orientation"),
        (tags::RESCALE_SLOPE, "Rescale Slope"),
    ] {
        let e = broken("un", |f| {
            edit(&f[2], |o| {
                let bytes = o.element(tag).unwrap().to_bytes().unwrap().into_owned();
                o.put(DataElement::new(tag, VR::UN, PrimitiveValue::from(bytes)));
            })
        });
        let DicomError::UnknownVr { attribute, path } = &e else {
            panic!("{e}")
        };
        assert!(attribute.starts_with(what), "{e}");
        assert!(path.ends_with("CT0003.dcm"));
    }
}

#[test]
fn mixed_sizes_orientations_and_other_classes_are_refused() {
    let e = broken("size", |f| {
        set_ds(&f[1], tags::PIXEL_SPACING, "0.8\\0.75");
    });
    assert!(matches!(e, DicomError::MixedSizes { .. }), "{e}");
    let e = broken("orient", |f| {
        set_ds(&f[1], tags::IMAGE_ORIENTATION_PATIENT, "1\\0\\0\\0\\0\\-1");
    });
    assert!(matches!(e, DicomError::MixedOrientation { .. }), "{e}");
    let e = broken("badorient", |f| {
        for p in f {
            set_ds(p, tags::IMAGE_ORIENTATION_PATIENT, "1\\0\\0\\0.5\\1\\0");
        }
    });
    assert!(matches!(e, DicomError::BadOrientation { .. }), "{e}");
    let e = broken("mr", |f| {
        for p in f {
            edit(p, |o| {
                o.put(DataElement::new(
                    tags::SOP_CLASS_UID,
                    VR::UI,
                    PrimitiveValue::from("1.2.840.10008.5.1.4.1.1.4"),
                ));
            });
        }
    });
    assert!(matches!(e, DicomError::NotCt { .. }), "{e}");
    let e = broken("enhanced", |f| {
        for p in f {
            edit(p, |o| {
                o.put(DataElement::new(
                    tags::SOP_CLASS_UID,
                    VR::UI,
                    PrimitiveValue::from(navi_ct::dicom::ENHANCED_CT_IMAGE_STORAGE),
                ));
                o.put(DataElement::new(
                    tags::NUMBER_OF_FRAMES,
                    VR::IS,
                    PrimitiveValue::from("6"),
                ));
            });
        }
    });
    assert!(matches!(e, DicomError::EnhancedCt { frames: 6, .. }), "{e}");
    let e = broken("noslope", |f| {
        edit(&f[0], |o| {
            o.remove_element(tags::RESCALE_SLOPE);
        });
    });
    assert!(
        matches!(e, DicomError::BadAttribute { attribute, .. } if attribute.starts_with("Rescale Slope")),
        "{e}"
    );
}

#[test]
fn an_undecodable_transfer_syntax_is_named() {
    let e = broken("j2k", |f| {
        let obj = open_file(&f[0]).unwrap();
        let uid = obj.meta().media_storage_sop_instance_uid().to_string();
        let obj = obj.into_inner();
        // Claims JPEG-LS: the header still parses, the pixel data would not.
        obj.with_exact_meta(
            FileMetaTableBuilder::new()
                .media_storage_sop_class_uid(navi_ct::dicom::CT_IMAGE_STORAGE)
                .media_storage_sop_instance_uid(uid)
                .transfer_syntax("1.2.840.10008.1.2.4.80")
                .build()
                .unwrap(),
        )
        .write_to_file(&f[0])
        .unwrap();
    });
    let DicomError::UnsupportedTransferSyntax { uid, name, .. } = &e else {
        panic!("{e}")
    };
    assert_eq!(uid, "1.2.840.10008.1.2.4.80");
    assert!(name.contains("JPEG-LS"), "{name}");
    assert!(e.to_string().contains("JPEG-LS"));
}

#[test]
fn writer_refuses_what_it_cannot_write() {
    let dir = scratch("wbad");
    let mut v = volume(axial());
    v.hu[3] = f32::NAN;
    assert!(matches!(
        write_series(&v, &dir, &SeriesMeta::default()),
        Err(DicomError::Write { .. })
    ));
    let v = volume(axial());
    for meta in [
        SeriesMeta {
            uid_root: "1.2.x".into(),
            ..SeriesMeta::default()
        },
        SeriesMeta {
            patient_name: "Ünïcode".into(),
            ..SeriesMeta::default()
        },
        SeriesMeta {
            date: "2026-01-01".into(),
            ..SeriesMeta::default()
        },
    ] {
        assert!(matches!(
            write_series(&v, &dir, &meta),
            Err(DicomError::BadMeta { .. })
        ));
    }
    assert_eq!(
        std::fs::read_dir(&dir).unwrap().count(),
        0,
        "a refusal writes nothing"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

mod fuzz {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig {
            // NAVI_FUZZ_CASES=N for a longer run.
            cases: std::env::var("NAVI_FUZZ_CASES").ok().and_then(|s| s.parse().ok()).unwrap_or(256),
            ..ProptestConfig::default()
        })]
        /// Random byte mutations (flips, truncation) of a valid slice never
        /// panic the loader: it loads or returns an error.
        #[test]
        fn mutated_files_never_panic(
            flips in proptest::collection::vec((0usize..1_000_000, any::<u8>()), 1..24),
            cut in proptest::option::of(0usize..1_000_000),
        ) {
            let dir = scratch("fuzz");
            let g = VolumeGeometry::axial(Vector3::zeros(), [1.0, 1.0, 2.0]);
            let v = Volume::new([4, 3, 2], (0..24).map(|x| x as f32).collect(), g, "").unwrap();
            let files = write_series(&v, &dir, &SeriesMeta::default()).unwrap();
            let mut bytes = std::fs::read(&files[0]).unwrap();
            for (at, b) in flips {
                let n = at % bytes.len();
                bytes[n] ^= b | 1;
            }
            if let Some(c) = cut {
                bytes.truncate(c % bytes.len());
            }
            std::fs::write(&files[0], &bytes).unwrap();
            let _ = load_series(&dir, None);
            std::fs::remove_dir_all(&dir).unwrap();
        }
    }
}
