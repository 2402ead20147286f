//! Accuracy of the skin-marker detector on noisy phantoms with partial-volume
//! edges (issue 11, section 2: centre error at most 0.25 of the in-plane voxel
//! size), axial and oblique, 0.5-1.0 mm pixels, 1-3 mm slices, holed markers
//! resting on the skin beside bone, a vessel, the table and the target board.
//!
//! `accuracy_bound_holds_on_fixed_seeds` runs in the normal test pass; the full
//! sweep prints its table with
//! `cargo test -p navi-ct --release --test markers_accuracy -- --ignored --nocapture`.

use nalgebra::Vector3;
use navi_ct::markers::{analyse_markers, MarkerParams};
use navi_ct::phantom::{generate, Orientation, PhantomSpec};

struct Case {
    pixel_mm: f64,
    slice_mm: f64,
    orientation: Orientation,
    noise_hu: f64,
    seed: u64,
}

/// Per-marker centre errors (mm) of one phantom; panics if a marker is missed
/// or something else is taken for one.
fn errors(case: &Case) -> Vec<f64> {
    // 110 mm in-plane field of view; 60 mm across slices for an axial series,
    // 100 mm for an oblique one (the markers, up to 50 mm from the centre,
    // must stay inside the turned grid).
    let fov_k = if case.orientation == Orientation::Axial {
        60.0
    } else {
        100.0
    };
    let n_in = (110.0 / case.pixel_mm).round() as usize;
    let n_k = (fov_k / case.slice_mm).round() as usize;
    let mut spec = PhantomSpec::for_grid(
        [n_in, n_in, n_k],
        [case.pixel_mm, case.pixel_mm, case.slice_mm],
        case.orientation.clone(),
    );
    for m in &mut spec.markers {
        m.z_mm = m.z_mm.clamp(-8.0, 8.0);
    }
    spec.noise_std_hu = case.noise_hu;
    spec.seed = case.seed;
    let (volume, truth) = generate(&spec).expect("phantom");
    let analysis =
        analyse_markers(&volume, &MarkerParams::new(spec.marker_diameter_mm)).expect("search");
    let found = &analysis.markers;
    assert_eq!(
        found.len(),
        truth.markers.len(),
        "pixel {} slice {} {:?} seed {}: found {:?}, rejected {:?}",
        case.pixel_mm,
        case.slice_mm,
        case.orientation,
        case.seed,
        found,
        analysis.rejected
    );
    truth
        .markers
        .iter()
        .map(|m| {
            let t = Vector3::from(m.center_lps_mm);
            found
                .iter()
                .map(|f| (f.center_lps_mm - t).norm())
                .fold(f64::INFINITY, f64::min)
        })
        .collect()
}

fn oblique(axis: [f64; 3], deg: f64) -> Orientation {
    Orientation::Rotated {
        axis_lps: axis,
        angle_deg: deg,
    }
}

fn orientations() -> Vec<Orientation> {
    vec![
        Orientation::Axial,
        oblique([1.0, 0.0, 0.0], 20.0),
        oblique([0.3, 1.0, 0.2], 35.0),
        oblique([1.0, 1.0, 1.0], 50.0),
        oblique([1.0, 0.0, 0.0], 90.0), // coronal
    ]
}

#[test]
fn accuracy_bound_holds_on_fixed_seeds() {
    let cases = [
        (1.0, 2.0, Orientation::Axial, 1),
        (1.0, 3.0, oblique([0.3, 1.0, 0.2], 35.0), 2),
        (0.7, 1.5, oblique([1.0, 1.0, 1.0], 50.0), 3),
        // Coronal: the table lies in the slice planes.
        (1.0, 2.0, oblique([1.0, 0.0, 0.0], 90.0), 4),
    ];
    for (pixel_mm, slice_mm, orientation, seed) in cases {
        let case = Case {
            pixel_mm,
            slice_mm,
            orientation,
            noise_hu: 20.0,
            seed,
        };
        for e in errors(&case) {
            assert!(
                e <= 0.25 * pixel_mm,
                "error {e:.3} mm > 0.25 x {pixel_mm} mm (slice {slice_mm}, {:?}, seed {seed})",
                case.orientation
            );
        }
    }
}

#[test]
#[ignore = "sweep: run in release with --ignored --nocapture"]
fn accuracy_sweep() {
    println!("pixel_mm slice_mm orientation                     n  mean_mm max_mm  max/pixel");
    let mut worst: f64 = 0.0;
    let mut every = Vec::new();
    for &pixel_mm in &[0.5, 0.75, 1.0] {
        for &slice_mm in &[1.0, 2.0, 3.0] {
            for (o, orientation) in orientations().into_iter().enumerate() {
                let mut all = Vec::new();
                for seed in 0..4 {
                    let case = Case {
                        pixel_mm,
                        slice_mm,
                        orientation: orientation.clone(),
                        noise_hu: 10.0 + 5.0 * seed as f64,
                        seed: 100 * o as u64 + seed,
                    };
                    all.extend(errors(&case));
                }
                let mean = all.iter().sum::<f64>() / all.len() as f64;
                let max = all.iter().copied().fold(0.0, f64::max);
                worst = worst.max(max / pixel_mm);
                every.extend(all.iter().map(|e| e / pixel_mm));
                println!(
                    "{pixel_mm:8} {slice_mm:8} {:<30} {:3} {mean:7.3} {max:7.3} {:6.3}",
                    match &orientation {
                        Orientation::Axial => "axial".to_string(),
                        Orientation::Rotated {
                            axis_lps,
                            angle_deg,
                        } => format!("{angle_deg} deg about {axis_lps:?}"),
                    },
                    all.len(),
                    max / pixel_mm
                );
            }
        }
    }
    let mean = every.iter().sum::<f64>() / every.len() as f64;
    println!(
        "{} markers: mean error / pixel {mean:.3}, worst max error / pixel: {worst:.3}",
        every.len()
    );
    assert!(worst <= 0.25);
}
