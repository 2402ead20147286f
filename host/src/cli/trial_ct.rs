//! `navi trial ct`: the
//! thesis's Table 7 trials, the CT workflow end to end on the in-process
//! emulated arm. All logic is `navi::workflow::ct_trial`; this file parses
//! the flags and prints.

use super::Context;
use crate::workflow::ct_trial::{self, CtTrialConfig, Strategy};
use serde_json::json;

/// Arguments of `navi trial ct`.
#[derive(Debug, clap::Args)]
pub struct TrialCtArgs {
    /// Registration strategy: 1 (touch probe) or 2 (optical localizer).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub strategy: u8,
    /// Target bead diameter, mm (the board carries 2, 4 and 10 mm beads).
    #[arg(long, default_value_t = 2.0)]
    pub sphere_mm: f64,
    #[arg(long, default_value_t = 24)]
    pub trials: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Strategy II: localizer noise per coordinate, mm (Table 3: 0.7).
    #[arg(long, default_value_t = 0.7)]
    pub localizer_std_mm: f64,
    /// Strategy I: hand tremor per joint, rad (the touching error).
    #[arg(long, default_value_t = 1e-4)]
    pub tremor_rad: f64,
    /// Print every trial's record in the JSON (`per_trial`).
    #[arg(long)]
    pub per_trial: bool,
}

pub fn run(args: &TrialCtArgs, ctx: &Context) -> anyhow::Result<()> {
    let strategy = Strategy::from_number(args.strategy)
        .ok_or_else(|| anyhow::anyhow!("--strategy must be 1 or 2"))?;
    let cfg = CtTrialConfig {
        localizer_std_mm: args.localizer_std_mm,
        tremor_rad: args.tremor_rad,
        ..CtTrialConfig::thesis(strategy, args.sphere_mm, args.trials, args.seed)
    };
    let report = ct_trial::run(&cfg)?;
    let s = &report.summary;
    if ctx.json {
        let mut out = json!({
            "strategy": args.strategy,
            "sphere_mm": args.sphere_mm,
            "trials": s.trials,
            "hits": s.hits,
            "error_mm": s.error_mm,
            "predicted_tre_mm": report.predicted_tre_mean_mm,
            "sphere_radius_mm": report.sphere_radius_mm,
            "predicted_hit_rate": report.predicted_hit_rate,
            "calibration_residual_mm": report.calibration_residual_mm,
            "emulated_s": report.emulated_s,
            "config": report.config,
        });
        if args.per_trial {
            out["per_trial"] = serde_json::to_value(&report.per_trial)?;
        }
        println!("{out}");
    } else {
        println!(
            "strategy {}: {} trials, {} hits ({:.0} %) on {} mm beads",
            args.strategy,
            s.trials,
            s.hits,
            100.0 * s.hits as f64 / s.trials.max(1) as f64,
            args.sphere_mm
        );
        println!(
            "tip error: mean {:.3} mm, rms {:.3} mm, max {:.3} mm",
            s.error_mm.mean, s.error_mm.rms, s.error_mm.max
        );
        println!(
            "predicted RMS error at the target {:.3} mm vs bead radius {:.3} mm (expected hit rate {:.0} %)",
            report.predicted_tre_mean_mm,
            report.sphere_radius_mm,
            100.0 * report.predicted_hit_rate
        );
        println!(
            "calibration residual at the tool {:.3} mm; {:.1} s of emulated arm time",
            report.calibration_residual_mm, report.emulated_s
        );
        for r in &report.per_trial {
            println!(
                "  trial {:2}: error {:.3} mm {}  registration {:.3} mm  predicted {:.3} mm  arm {:.3} mm  CT markers {:.3} mm",
                r.trial,
                r.error_mm,
                if r.hit { "hit " } else { "miss" },
                r.registration_error_mm,
                r.predicted_tre_mm,
                r.arm_error_mm,
                r.ct_marker_error_mm
            );
        }
    }
    Ok(())
}
