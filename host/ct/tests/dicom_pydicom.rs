//! Real DICOM files from pydicom's test data and the PyPI package
//! pydicom-data: each loads (and then equals pydicom's own reading, HU and
//! geometry) or is refused with the precise reason. pydicom also reads the
//! writer's files. The peer is tests/python/dicom_reference.py. Without
//! pydicom these tests print `skipped: ...`; NAVI_REQUIRE_PYDICOM=1 makes
//! them fail instead (`python3 -m pip install pydicom pydicom-data numpy`).

use std::path::PathBuf;
use std::process::Command;

use nalgebra::Vector3;
use navi_ct::dicom::{load_series, load_series_report, write_series, DicomError, SeriesMeta};
use navi_ct::{Volume, VolumeGeometry};
use serde_json::Value;

const SCRIPT: &str = concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/tests/python/dicom_reference.py"
);

fn python() -> String {
    std::env::var("NAVI_PYTHON").unwrap_or_else(|_| "python3".into())
}

/// The two data folders, or `None` (skip) when pydicom is missing.
fn data_dirs() -> Option<(PathBuf, Option<PathBuf>)> {
    let out = Command::new(python()).args([SCRIPT, "dirs"]).output();
    let ok = out.as_ref().is_ok_and(|o| o.status.success());
    if !ok {
        let why = match &out {
            Ok(o) => String::from_utf8_lossy(&o.stderr).into_owned(),
            Err(e) => e.to_string(),
        };
        assert!(
            std::env::var("NAVI_REQUIRE_PYDICOM").as_deref() != Ok("1"),
            "NAVI_REQUIRE_PYDICOM=1 but pydicom is missing ({why}): python3 -m pip install pydicom pydicom-data numpy"
        );
        println!("skipped: pydicom missing (python3 -m pip install pydicom pydicom-data numpy)");
        return None;
    }
    let v: Value = serde_json::from_slice(&out.unwrap().stdout).unwrap();
    let extra = v["pydicom_data"]
        .as_str()
        .filter(|s| !s.is_empty())
        .map(PathBuf::from);
    if extra.is_none() {
        assert!(
            std::env::var("NAVI_REQUIRE_PYDICOM").as_deref() != Ok("1"),
            "NAVI_REQUIRE_PYDICOM=1 but the package pydicom-data is missing"
        );
    }
    Some((PathBuf::from(v["pydicom"].as_str().unwrap()), extra))
}

fn pydicom_read(files: &[PathBuf]) -> Vec<Value> {
    let mut cmd = Command::new(python());
    cmd.args([SCRIPT, "read"]).args(files);
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    v.as_array().unwrap().clone()
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("navi-ct-py-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Copies `files` into a fresh folder (the data folders mix many series).
fn folder_of(name: &str, files: &[PathBuf]) -> PathBuf {
    let d = scratch(name);
    for f in files {
        std::fs::copy(f, d.join(f.file_name().unwrap())).unwrap();
    }
    d
}

fn vec3(v: &Value, at: usize) -> Vector3<f64> {
    let a = v.as_array().unwrap();
    Vector3::new(
        a[at].as_f64().unwrap(),
        a[at + 1].as_f64().unwrap(),
        a[at + 2].as_f64().unwrap(),
    )
}

/// Our volume equals pydicom's reading of the same files, slice by slice.
fn assert_matches_pydicom(v: &Volume, files: &[PathBuf]) {
    let refs = pydicom_read(files);
    assert_eq!(refs.len(), v.dims[2]);
    for (k, r) in refs.iter().enumerate() {
        assert_eq!(r["cols"].as_u64().unwrap() as usize, v.dims[0]);
        assert_eq!(r["rows"].as_u64().unwrap() as usize, v.dims[1]);
        let ipp = vec3(&r["ipp"], 0);
        let want = v.geometry.voxel_to_lps([0.0, 0.0, k as f64]);
        assert!((ipp - want).norm() < 1e-3, "slice {k}: {ipp:?} vs {want:?}");
        assert!((vec3(&r["iop"], 0) - v.geometry.i_dir_lps).norm() < 1e-4);
        assert!((vec3(&r["iop"], 3) - v.geometry.j_dir_lps).norm() < 1e-4);
        let ps = r["pixel_spacing"].as_array().unwrap();
        assert!((ps[0].as_f64().unwrap() - v.geometry.spacing_mm[1]).abs() < 1e-9);
        assert!((ps[1].as_f64().unwrap() - v.geometry.spacing_mm[0]).abs() < 1e-9);
        let hu = r["hu"].as_array().unwrap();
        let ours = v.slice(k).unwrap();
        assert_eq!(hu.len(), ours.len());
        for (n, (a, b)) in hu.iter().zip(ours).enumerate() {
            let a = a.as_f64().unwrap();
            assert!(
                (a - f64::from(*b)).abs() < 1e-3,
                "slice {k} pixel {n}: {a} vs {b}"
            );
        }
    }
}

/// Expected outcome of the JPEG 2000 files in this build.
const J2K: &str = if cfg!(feature = "jpeg2000") {
    "loads-j2k"
} else {
    "UnsupportedTransferSyntax"
};

fn variant(e: &DicomError) -> String {
    format!("{e:?}")
        .split([' ', '{', '('])
        .next()
        .unwrap()
        .to_string()
}

#[test]
fn real_ct_files_load_or_are_refused_precisely() {
    let Some((py, extra)) = data_dirs() else {
        return;
    };
    let dd = py.join("dicomdirtests");
    let dir_files = |p: PathBuf| -> Vec<PathBuf> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(p)
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        v.sort();
        v
    };
    // (name, files, expected: "loads" or the DicomError variant)
    let mut cases: Vec<(&str, Vec<PathBuf>, &str)> = vec![
        ("CT_small", vec![py.join("CT_small.dcm")], "loads"),
        ("CT5N", dir_files(dd.join("98892001/CT5N")), "loads"),
        // Four slices: 1.25 mm apart but one gap of 202.5 mm (= 162 x 1.25).
        (
            "CT2 uneven",
            dir_files(dd.join("77654033/CT2")),
            "MissingSlices",
        ),
        // A sagittal and a coronal slice in one series.
        (
            "CT2N",
            dir_files(dd.join("98892001/CT2N")),
            "MixedOrientation",
        ),
        ("MR_small_RLE", vec![py.join("MR_small_RLE.dcm")], "NotCt"),
        ("rtdose", vec![py.join("rtdose.dcm")], "NotCt"),
        ("JPEG2000 (NM)", vec![py.join("JPEG2000.dcm")], "NotCt"),
        ("no_meta", vec![py.join("no_meta.dcm")], "NoDicomFiles"),
        ("693_J2KI", vec![py.join("693_J2KI.dcm")], J2K),
    ];
    if let Some(x) = &extra {
        cases.extend([
            ("693_UNCI", vec![x.join("693_UNCI.dcm")], "loads"),
            ("693_UNCR", vec![x.join("693_UNCR.dcm")], "loads"),
            ("693_J2KR", vec![x.join("693_J2KR.dcm")], J2K),
            (
                "explicit_VR-UN",
                vec![x.join("explicit_VR-UN.dcm")],
                "UnknownVr",
            ),
            (
                "eCT_Supplemental",
                vec![x.join("eCT_Supplemental.dcm")],
                "EnhancedCt",
            ),
            ("JPEG-LL (NM)", vec![x.join("JPEG-LL.dcm")], "NotCt"),
        ]);
    }
    let mut table = Vec::new();
    for (name, files, want) in &cases {
        if *want == "loads-j2k" {
            // pydicom needs a plugin to decode JPEG 2000: compared with the
            // uncompressed copies of the same slice below instead.
            let dir = folder_of(name, files);
            let l = load_series_report(&dir, None).unwrap_or_else(|e| panic!("{name}: {e}"));
            table.push(format!("{name}: loads {:?} (JPEG 2000)", l.volume.dims));
            std::fs::remove_dir_all(&dir).unwrap();
            continue;
        }
        let dir = folder_of(&name.replace(' ', "_"), files);
        match load_series_report(&dir, None) {
            Ok(l) => {
                assert_eq!(*want, "loads", "{name} loaded: {:?}", l.volume.dims);
                assert_matches_pydicom(&l.volume, &l.files);
                table.push(format!(
                    "{name}: loads {:?} {:?}",
                    l.volume.dims, l.volume.geometry.spacing_mm
                ));
            }
            Err(e) => {
                assert_eq!(variant(&e), *want, "{name}: {e}");
                table.push(format!("{name}: refused: {e}"));
            }
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
    for line in &table {
        println!("{line}");
    }
}

#[cfg(feature = "jpeg2000")]
#[test]
fn jpeg2000_slices_equal_their_uncompressed_copies() {
    let Some((py, extra)) = data_dirs() else {
        return;
    };
    let Some(x) = extra else {
        println!("skipped: pydicom-data missing (python3 -m pip install pydicom-data)");
        return;
    };
    let load = |p: PathBuf| {
        let d = folder_of(
            &format!("j2k-{}", p.file_stem().unwrap().to_string_lossy()),
            &[p],
        );
        let v = load_series(&d, None).unwrap();
        std::fs::remove_dir_all(&d).unwrap();
        v
    };
    let unc = load(x.join("693_UNCR.dcm"));
    let lossless = load(x.join("693_J2KR.dcm"));
    assert_eq!(lossless.geometry, unc.geometry);
    assert_eq!(
        lossless.hu, unc.hu,
        "lossless JPEG 2000 must decode exactly"
    );
    let unci = load(x.join("693_UNCI.dcm"));
    let lossy = load(py.join("693_J2KI.dcm"));
    let mean_abs = lossy
        .hu
        .iter()
        .zip(&unci.hu)
        .map(|(a, b)| f64::from((a - b).abs()))
        .sum::<f64>()
        / lossy.hu.len() as f64;
    println!("693_J2KI vs 693_UNCI: mean |HU difference| {mean_abs:.2}");
    assert!(
        mean_abs < 20.0,
        "lossy JPEG 2000 off by {mean_abs} HU on average"
    );
}

#[test]
fn ct5n_geometry_is_read_as_pydicom_reads_it() {
    let Some((py, _)) = data_dirs() else {
        return;
    };
    let src = py.join("dicomdirtests/98892001/CT5N");
    let v = load_series(&src, None).unwrap();
    assert_eq!(v.dims, [16, 16, 5]);
    // Lowest slice first along the normal (+z): Image Position z -1.2375.
    assert!((v.geometry.origin_lps_mm - Vector3::new(-72.199997, -143.0, -1.2375)).norm() < 1e-6);
    assert!((v.geometry.spacing_mm[2] - 2.5).abs() < 1e-6);
    assert!((v.geometry.spacing_mm[0] - 0.488281).abs() < 1e-9);
}

#[test]
fn several_real_series_in_one_folder_are_listed() {
    let Some((py, _)) = data_dirs() else {
        return;
    };
    let dd = py.join("dicomdirtests/98892001");
    let mut files: Vec<PathBuf> = Vec::new();
    for sub in ["CT5N", "CT2N"] {
        for e in std::fs::read_dir(dd.join(sub)).unwrap() {
            files.push(e.unwrap().path());
        }
    }
    let dir = folder_of("several", &files);
    let e = load_series(&dir, None).unwrap_err();
    let DicomError::SeveralSeries { series } = &e else {
        panic!("{e}")
    };
    let mut counts: Vec<usize> = series.iter().map(|s| s.slices).collect();
    counts.sort();
    assert_eq!(counts, vec![2, 5]);
    let five = series.iter().find(|s| s.slices == 5).unwrap();
    assert_eq!(
        load_series(&dir, Some(&five.series_uid)).unwrap().dims,
        [16, 16, 5]
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn pydicom_reads_the_writers_files() {
    if data_dirs().is_none() {
        return;
    }
    let i = Vector3::new(0.6, 0.8, 0.0);
    let j = Vector3::new(0.0, 0.0, -1.0);
    let g = VolumeGeometry {
        origin_lps_mm: Vector3::new(-50.25, 12.5, 100.0),
        i_dir_lps: i,
        j_dir_lps: j,
        k_dir_lps: i.cross(&j),
        spacing_mm: [0.75, 0.5, 3.0],
    };
    let dims = [20, 10, 4];
    let hu: Vec<f32> = (0..dims[0] * dims[1] * dims[2])
        .map(|n| -1024.0 + (n as f32 * 7.3) % 3000.0)
        .collect();
    let v = Volume::new(dims, hu, g, "").unwrap();
    let dir = scratch("ours");
    let files = write_series(&v, &dir, &SeriesMeta::default()).unwrap();
    let refs = pydicom_read(&files);
    for r in &refs {
        assert_eq!(
            r["missing"].as_array().unwrap().len(),
            0,
            "{}",
            r["missing"]
        );
        assert_eq!(r["sop_class"], navi_ct::dicom::CT_IMAGE_STORAGE);
    }
    // HU as pydicom decodes them: within the rescale quantisation (slope 1).
    let mut q = v.clone();
    for x in &mut q.hu {
        *x = x.round();
    }
    assert_matches_pydicom(&q, &files);
    std::fs::remove_dir_all(&dir).unwrap();
}
