//! Calibration report: position residuals before and after (histogram and
//! per-pose bars) and the identified error parameters with their standard
//! errors. From the poses CSV (`navi calib-dataset` / a measured set: the
//! calibration is run here, so every number is available), or from
//! `navi calibrate --json` output (summary statistics only: that output has
//! no per-pose residuals or standard errors).

use std::path::Path;

use nalgebra::DMatrix;

use super::{bad, bar_chart, draw_err, read, read_json, Figure, Report, ReportError, FIGURE_SIZE};
use crate::kinematics::calibration::{calibrate, position_errors_mm, CalibrationOptions};
use crate::kinematics::{ErrorParams, NaviModel};

/// Standard errors of the identified parameters: sigma^2 (J^T J)^-1 on the
/// position rows at the calibrated parameters, sigma^2 = SSR / (3n - p).
fn standard_errors(
    params: &ErrorParams,
    measurements: &[crate::kinematics::calibration::Measurement],
    identified: &[usize],
    residuals_mm: &[f64],
) -> Option<Vec<f64>> {
    let model = NaviModel::new(params);
    let p = identified.len();
    let rows = 3 * measurements.len();
    if rows <= p {
        return None;
    }
    let mut j = DMatrix::<f64>::zeros(rows, p);
    for (m_i, m) in measurements.iter().enumerate() {
        let (_, jac) = model.identification_jacobian(&m.q_rad).ok()?;
        for r in 0..3 {
            for (c, &k) in identified.iter().enumerate() {
                j[(3 * m_i + r, c)] = jac[(r, k - 1)];
            }
        }
    }
    let ssr: f64 = residuals_mm.iter().map(|e| e * e).sum();
    let sigma2 = ssr / (rows - p) as f64;
    // Pseudo-inverse: a direction the positions cannot see (the fixing
    // used rotations too) gives no standard error instead of a huge one.
    let jtj = j.transpose() * &j;
    let svd = jtj.clone().svd(true, true);
    let tol = svd.singular_values.max() * 1e-12;
    let cov = svd.pseudo_inverse(tol).ok()?;
    Some(
        (0..p)
            .map(|i| {
                let v = sigma2 * cov[(i, i)];
                if jtj[(i, i)] > 0.0 && v.is_finite() {
                    v.max(0.0).sqrt()
                } else {
                    f64::NAN
                }
            })
            .collect(),
    )
}

fn histogram(before: &[f64], after: &[f64]) -> Result<String, ReportError> {
    use plotters::prelude::*;
    let max = before
        .iter()
        .chain(after)
        .copied()
        .fold(0.0_f64, f64::max)
        .max(1e-6);
    let bins = 20usize;
    let width = max / bins as f64;
    let count = |v: &[f64]| {
        let mut c = vec![0u32; bins];
        for x in v {
            c[((x / width) as usize).min(bins - 1)] += 1;
        }
        c
    };
    let (cb, ca) = (count(before), count(after));
    let top = cb.iter().chain(&ca).copied().max().unwrap_or(1) as f64 * 1.1;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, FIGURE_SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("Position residuals", ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..max, 0.0..top)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_desc("residual (mm)")
            .y_desc("poses")
            .draw()
            .map_err(draw_err)?;
        for (c, colour, label) in [
            (&cb, RGBColor(214, 39, 40), "before"),
            (&ca, RGBColor(43, 93, 156), "after"),
        ] {
            chart
                .draw_series(c.iter().enumerate().map(|(i, &n)| {
                    Rectangle::new(
                        [(i as f64 * width, 0.0), ((i + 1) as f64 * width, n as f64)],
                        colour.mix(0.55).filled(),
                    )
                }))
                .map_err(draw_err)?
                .label(label)
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 12, y + 5)], colour.filled())
                });
        }
        chart
            .configure_series_labels()
            .background_style(WHITE)
            .border_style(BLACK)
            .draw()
            .map_err(draw_err)?;
        root.present().map_err(draw_err)?;
    }
    Ok(svg)
}

fn per_pose(before: &[f64], after: &[f64]) -> Result<String, ReportError> {
    use plotters::prelude::*;
    let n = before.len();
    let top = before
        .iter()
        .chain(after)
        .copied()
        .fold(0.0_f64, f64::max)
        .max(1e-6)
        * 1.1;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, FIGURE_SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("Residual per pose", ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..n as f64, 0.0..top)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_desc("pose")
            .y_desc("residual (mm)")
            .draw()
            .map_err(draw_err)?;
        for (v, colour, label, off) in [
            (before, RGBColor(214, 39, 40), "before", 0.0),
            (after, RGBColor(43, 93, 156), "after", 0.45),
        ] {
            chart
                .draw_series(v.iter().enumerate().map(|(i, &e)| {
                    let x = i as f64 + 0.05 + off;
                    Rectangle::new([(x, 0.0), (x + 0.45, e)], colour.filled())
                }))
                .map_err(draw_err)?
                .label(label)
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 12, y + 5)], colour.filled())
                });
        }
        chart
            .configure_series_labels()
            .background_style(WHITE)
            .border_style(BLACK)
            .draw()
            .map_err(draw_err)?;
        root.present().map_err(draw_err)?;
    }
    Ok(svg)
}

fn stats_line(what: &str, v: &serde_json::Value) -> String {
    let f = |k: &str| v[k].as_f64().map_or("?".into(), |x| format!("{x:.4}"));
    format!(
        "{what}: mean {} mm, std {} mm, max {} mm",
        f("mean_mm"),
        f("std_mm"),
        f("max_mm")
    )
}

/// The report from a poses CSV or `navi calibrate --json` output.
pub fn build(input: &Path) -> Result<Report, ReportError> {
    let text = read(input)?;
    if text.trim_start().starts_with('{') {
        return from_summary(input);
    }
    let measurements = crate::cli::kin::read_poses_csv(&text).map_err(|e| {
        bad(
            input,
            format!("{e:#}; give the poses CSV of navi calibrate or its --json output"),
        )
    })?;
    let initial = ErrorParams::NOMINAL;
    let rep = calibrate(&measurements, &initial, &CalibrationOptions::default())
        .map_err(|e| bad(input, e.to_string()))?;
    let before =
        position_errors_mm(&initial, &measurements).map_err(|e| bad(input, e.to_string()))?;
    let after =
        position_errors_mm(&rep.params, &measurements).map_err(|e| bad(input, e.to_string()))?;
    let se = standard_errors(&rep.params, &measurements, &rep.identified, &after);
    let rows: Vec<Vec<String>> = rep
        .identified
        .iter()
        .enumerate()
        .map(|(i, &k)| {
            vec![
                format!("dk{k}"),
                format!("{:.5}", rep.params.0[k - 1]),
                se.as_ref()
                    .map(|s| s[i])
                    .filter(|v| v.is_finite())
                    .map_or("n/a".into(), |v| format!("{v:.5}")),
            ]
        })
        .collect();
    let params: Vec<(String, f64)> = rep
        .identified
        .iter()
        .map(|&k| (format!("{k}"), rep.params.0[k - 1].abs()))
        .collect();
    let mut figures = vec![
        Figure {
            name: "histogram",
            caption: "Histogram of the position residuals before and after calibration".into(),
            svg: histogram(&before, &after)?,
        },
        Figure {
            name: "per-pose",
            caption: "Position residual of each pose, before and after".into(),
            svg: per_pose(&before, &after)?,
        },
    ];
    figures.push(Figure {
        name: "parameters",
        caption: "Identified parameters |dk| with one standard error (units of each parameter: mm or rad)".into(),
        svg: bar_chart(
            "Identified parameters",
            "|dk|",
            &params,
            se.as_ref()
                .map(|s| s.iter().map(|v| if v.is_finite() { *v } else { 0.0 }).collect::<Vec<_>>())
                .as_deref(),
        )?,
    });
    let b = crate::kinematics::calibration::ResidualStats::of(&before);
    let a = crate::kinematics::calibration::ResidualStats::of(&after);
    Ok(Report {
        title: "Calibration report".into(),
        summary: vec![
            format!(
                "{} poses from {}; rank {}, condition {:.3e}, {} iterations",
                measurements.len(),
                input.display(),
                rep.rank,
                rep.condition,
                rep.iterations
            ),
            format!(
                "before: mean {:.4} mm, std {:.4} mm, max {:.4} mm",
                b.mean_mm, b.std_mm, b.max_mm
            ),
            format!(
                "after: mean {:.4} mm, std {:.4} mm, max {:.4} mm",
                a.mean_mm, a.std_mm, a.max_mm
            ),
            format!("fixed (not identifiable): {:?}", rep.fixed),
        ],
        table: Some((
            vec!["parameter".into(), "value".into(), "standard error".into()],
            rows,
        )),
        figures,
    })
}

fn from_summary(input: &Path) -> Result<Report, ReportError> {
    let v = read_json(input)?;
    let stat = |k: &str| -> Result<[f64; 3], ReportError> {
        let s = &v[k];
        let g = |f: &str| {
            s[f].as_f64().filter(|x| x.is_finite()).ok_or_else(|| {
                bad(
                    input,
                    format!("\"{k}\".\"{f}\" is missing or not a number; give navi calibrate --json output"),
                )
            })
        };
        Ok([g("mean_mm")?, g("std_mm")?, g("max_mm")?])
    };
    let (b, a) = (stat("before")?, stat("after")?);
    let bars: Vec<(String, f64)> = ["mean", "std", "max"]
        .iter()
        .zip(b.iter().zip(&a))
        .flat_map(|(n, (x, y))| [(format!("{n} before"), *x), (format!("{n} after"), *y)])
        .collect();
    Ok(Report {
        title: "Calibration report (summary)".into(),
        summary: vec![
            format!("from {}: {} poses, rank {}", input.display(), v["poses"], v["rank"]),
            stats_line("before", &v["before"]),
            stats_line("after", &v["after"]),
            format!("identified: {}; fixed: {}", v["identified"], v["fixed"]),
            "navi calibrate --json has no per-pose residuals or standard errors: give the poses CSV for the full report".into(),
        ],
        table: None,
        figures: vec![Figure {
            name: "residuals",
            caption: "Position residual statistics before and after calibration".into(),
            svg: bar_chart("Residuals before / after", "mm", &bars, None)?,
        }],
    })
}
