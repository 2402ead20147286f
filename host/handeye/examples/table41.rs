//! The shape of the UR5 thesis's Table 4.1 / Figures 4.1-4.2: calibration
//! error against the number of poses (10 to 620), separable, simultaneous
//! and refined, on the thesis-like synthetic set-up
//! ([`navi_handeye::sim::Scenario::thesis_like`]: 180 mm cube, rotations up
//! to 30 deg, tracker 0.25 mm / 0.1 deg, robot 0.05 mm / 0.01 deg), ten
//! calibration runs per size (as the thesis's ten routines). Prints a
//! markdown table and writes a CSV (first argument, default
//! `handeye-table41.csv`) the README figure is drawn from.
//!
//! Columns: the thesis's metrics (per-pose residual rotation and
//! translation, mean and std over the poses; sum of squares of the
//! Frobenius norm; relative error), averaged over the runs, and what only
//! synthetic data can give: the error of each unknown against the truth.
//!
//! `cargo run -p navi-handeye --release --example table41 [out.csv]`

use navi_handeye::metrics::truth_error;
use navi_handeye::sim::Scenario;
use navi_handeye::{calibrate, Method};
use std::fmt::Write as _;

const SIZES: [usize; 12] = [10, 20, 30, 50, 100, 150, 200, 300, 400, 500, 600, 620];
const RUNS: u64 = 10;

fn main() {
    let out = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "handeye-table41.csv".into());
    let s = Scenario::thesis_like();
    let mut csv = String::from(
        "poses,method,rot_deg_mean,rot_deg_std,trans_mm_mean,trans_mm_std,dx_mm,dy_mm,dz_mm,frobenius_sum_sq,relative_error,\
base_rot_err_deg,base_trans_err_mm,tool_rot_err_deg,tool_trans_err_mm\n",
    );
    println!("| poses | method | rotation residual deg | translation residual mm | Frobenius SS | relative | base_in_ref err deg / mm | tool_in_ee err deg / mm |");
    println!("|---|---|---|---|---|---|---|---|");
    for &n in &SIZES {
        for m in [Method::Separable, Method::Simultaneous, Method::Refined] {
            let mut acc = [0.0f64; 14];
            for run in 0..RUNS {
                let (noisy, _) = s.draw(n, 41_000 + 100 * n as u64 + run);
                let r = calibrate(&noisy, m, &s.noise).expect("well-conditioned synthetic poses");
                let e = truth_error(&r.calibration, &s.truth);
                let x = &r.metrics;
                let v = [
                    x.rot_deg.mean,
                    x.rot_deg.std,
                    x.trans_mm.mean,
                    x.trans_mm.std,
                    x.dx_mm.mean,
                    x.dy_mm.mean,
                    x.dz_mm.mean,
                    x.frobenius_sum_sq,
                    x.relative_error,
                    e.base_in_ref_rot_deg,
                    e.base_in_ref_trans_mm,
                    e.tool_in_ee_rot_deg,
                    e.tool_in_ee_trans_mm,
                    0.0,
                ];
                for (a, b) in acc.iter_mut().zip(v) {
                    *a += b / RUNS as f64;
                }
            }
            let mut line = format!("{n},{}", m.name());
            for a in &acc[..13] {
                write!(line, ",{a:.6e}").unwrap();
            }
            csv.push_str(&line);
            csv.push('\n');
            println!(
                "| {n} | {} | {:.3} +/- {:.3} | {:.3} +/- {:.3} | {:.4} | {:.5} | {:.4} / {:.3} | {:.4} / {:.3} |",
                m.name(),
                acc[0], acc[1], acc[2], acc[3], acc[7], acc[8], acc[9], acc[10], acc[11], acc[12]
            );
        }
    }
    std::fs::write(&out, csv).expect("write the CSV");
    eprintln!("wrote {out}");
}
