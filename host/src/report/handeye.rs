//! Hand-eye report: calibration error against the number of poses for each
//! method, from a table like `host/handeye/docs/table41.csv` (columns
//! `poses`, `method`, `rot_deg_mean`, `trans_mm_mean`, ...): one figure for
//! the rotation error, one for the translation error.

use std::collections::BTreeMap;
use std::path::Path;

use super::{bad, draw_err, read, Figure, Report, ReportError, FIGURE_SIZE};

/// `(poses, value)` per method.
type Curves = BTreeMap<String, Vec<(f64, f64)>>;

fn figure(title: &str, y_label: &str, curves: &Curves) -> Result<String, ReportError> {
    use plotters::prelude::*;
    let pts = curves.values().flatten();
    let xmax = pts.clone().map(|p| p.0).fold(0.0_f64, f64::max) * 1.05 + 1.0;
    let ymax = pts.map(|p| p.1).fold(0.0_f64, f64::max).max(1e-6) * 1.15;
    let palette = [
        RGBColor(43, 93, 156),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        RGBColor(255, 127, 14),
    ];
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, FIGURE_SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(0.0..xmax, 0.0..ymax)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_desc("poses")
            .y_desc(y_label)
            .draw()
            .map_err(draw_err)?;
        for (i, (method, pts)) in curves.iter().enumerate() {
            let c = palette[i % palette.len()];
            chart
                .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                .map_err(draw_err)?
                .label(method.as_str())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], c.stroke_width(2)));
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled())))
                .map_err(draw_err)?;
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

/// The report from the hand-eye table CSV.
pub fn build(input: &Path) -> Result<Report, ReportError> {
    let text = read(input)?;
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let head: Vec<&str> = lines
        .next()
        .ok_or_else(|| {
            bad(
                input,
                "empty: give a table like host/handeye/docs/table41.csv",
            )
        })?
        .split(',')
        .map(str::trim)
        .collect();
    let col = |name: &str| {
        head.iter().position(|h| *h == name).ok_or_else(|| {
            bad(
                input,
                format!("no column \"{name}\": give a table like host/handeye/docs/table41.csv (poses,method,rot_deg_mean,trans_mm_mean,...)"),
            )
        })
    };
    let (cp, cm, cr, ct) = (
        col("poses")?,
        col("method")?,
        col("rot_deg_mean")?,
        col("trans_mm_mean")?,
    );
    let mut rot = Curves::new();
    let mut trans = Curves::new();
    for (n, line) in lines.enumerate() {
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        let num = |c: usize| {
            f.get(c)
                .and_then(|s| s.parse::<f64>().ok())
                .filter(|x| x.is_finite())
                .ok_or_else(|| {
                    bad(
                        input,
                        format!("row {}: column {} is not a number", n + 2, head[c]),
                    )
                })
        };
        let method = f
            .get(cm)
            .ok_or_else(|| bad(input, format!("row {}: too few columns", n + 2)))?
            .to_string();
        let poses = num(cp)?;
        rot.entry(method.clone())
            .or_default()
            .push((poses, num(cr)?));
        trans.entry(method).or_default().push((poses, num(ct)?));
    }
    if rot.is_empty() {
        return Err(bad(input, "no data rows"));
    }
    for c in rot.values_mut().chain(trans.values_mut()) {
        c.sort_by(|a, b| a.0.total_cmp(&b.0));
    }
    let rows = rot
        .iter()
        .map(|(m, pts)| {
            let last = pts.last().copied().unwrap_or((0.0, 0.0));
            let t = trans[m].last().copied().unwrap_or((0.0, 0.0));
            vec![
                m.clone(),
                format!("{}", last.0),
                format!("{:.3}", last.1),
                format!("{:.3}", t.1),
            ]
        })
        .collect();
    Ok(Report {
        title: "Hand-eye calibration report".into(),
        summary: vec![format!("from {}: {} methods", input.display(), rot.len())],
        table: Some((
            [
                "method",
                "most poses",
                "rotation error (deg)",
                "translation error (mm)",
            ]
            .map(String::from)
            .to_vec(),
            rows,
        )),
        figures: vec![
            Figure {
                name: "rotation",
                caption: "Mean rotation error against the number of poses".into(),
                svg: figure("Rotation error", "deg", &rot)?,
            },
            Figure {
                name: "translation",
                caption: "Mean translation error against the number of poses".into(),
                svg: figure("Translation error", "mm", &trans)?,
            },
        ],
    })
}
