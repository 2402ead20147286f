//! Bus report: one full-state bus cycle on the wire (the LATCH general
//! call, then one latched-reply read per joint), drawn from the timing
//! model ([`navi_protocol::timing`]) at the clock and joint count of a
//! `navi bus-budget --json` output, with each transaction split into its
//! START, address, data, STOP and bus-free phases. The input's cycle time
//! must match the model's (else it came from another model version).

use std::path::Path;

use navi_protocol::i2c::{GeneralCall, LatchedReply};
use navi_protocol::timing::{full_state_cycle_ns, BusTiming, Transaction};

use super::{bad, draw_err, read_json, Figure, Report, ReportError};

/// One phase of a transaction on the wire.
#[derive(Debug, Clone, PartialEq)]
pub struct Phase {
    pub what: &'static str,
    pub start_ns: u64,
    pub end_ns: u64,
}

/// The phases of one transaction starting at `t0_ns`.
pub fn phases(timing: &BusTiming, tx: &Transaction, t0_ns: u64) -> Vec<Phase> {
    let mut t = t0_ns;
    let mut out = Vec::new();
    let mut push = |what, d: u64, t: &mut u64| {
        out.push(Phase {
            what,
            start_ns: *t,
            end_ns: *t + d,
        });
        *t += d;
    };
    push("start", timing.t_hd_sta_ns() as u64, &mut t);
    let byte = timing.clock_periods_ns(9);
    match *tx {
        Transaction::Write { len } | Transaction::Read { len } => {
            push("address", byte, &mut t);
            push("data", timing.clock_periods_ns(9 * len as u64), &mut t);
        }
        Transaction::WriteRead {
            write_len,
            read_len,
        } => {
            push("address", byte, &mut t);
            push(
                "data",
                timing.clock_periods_ns(9 * write_len as u64),
                &mut t,
            );
            push(
                "start",
                (timing.t_su_sta_ns() + timing.t_hd_sta_ns()) as u64,
                &mut t,
            );
            push("address", byte, &mut t);
            push("data", timing.clock_periods_ns(9 * read_len as u64), &mut t);
        }
    }
    push("stop", timing.t_su_sto_ns() as u64, &mut t);
    push("bus free", timing.t_buf_ns() as u64, &mut t);
    out
}

/// The build of the cycle: `(row label, phases)` per transaction.
pub fn cycle(joints: u8, timing: &BusTiming) -> Vec<(String, Vec<Phase>)> {
    let mut t = 0;
    let mut rows = Vec::new();
    let latch = Transaction::write(GeneralCall::LEN);
    rows.push((
        "LATCH (general call)".to_string(),
        phases(timing, &latch, t),
    ));
    t += timing.transaction_time_ns(&latch);
    let read = Transaction::read(LatchedReply::LEN);
    for j in 1..=joints {
        rows.push((format!("read joint {j}"), phases(timing, &read, t)));
        t += timing.transaction_time_ns(&read);
    }
    rows
}

fn colour(what: &str) -> plotters::style::RGBColor {
    use plotters::style::RGBColor;
    match what {
        "start" => RGBColor(44, 160, 44),
        "address" => RGBColor(255, 127, 14),
        "data" => RGBColor(43, 93, 156),
        "stop" => RGBColor(214, 39, 40),
        _ => RGBColor(190, 190, 190),
    }
}

fn figure(rows: &[(String, Vec<Phase>)], budget_us: Option<f64>) -> Result<String, ReportError> {
    use plotters::prelude::*;
    let end_us = rows
        .last()
        .and_then(|r| r.1.last())
        .map_or(1.0, |p| p.end_ns as f64 / 1000.0);
    let xmax = budget_us.unwrap_or(0.0).max(end_us) * 1.05;
    let n = rows.len();
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (720, 80 + 34 * n as u32)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("One bus cycle on the wire", ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(150)
            .build_cartesian_2d(0.0..xmax, 0.0..n as f64)
            .map_err(draw_err)?;
        let labels: Vec<String> = rows.iter().map(|r| r.0.clone()).collect();
        chart
            .configure_mesh()
            .disable_y_mesh()
            .x_desc("time in the cycle (us)")
            .y_labels(n * 2 + 1)
            .y_label_formatter(&|y| {
                let f = y.fract();
                if (f - 0.5).abs() < 0.01 {
                    labels
                        .get(n - 1 - (*y as usize))
                        .cloned()
                        .unwrap_or_default()
                } else {
                    String::new()
                }
            })
            .draw()
            .map_err(draw_err)?;
        for (i, (_, ph)) in rows.iter().enumerate() {
            let y0 = (n - 1 - i) as f64 + 0.15;
            chart
                .draw_series(ph.iter().map(|p| {
                    Rectangle::new(
                        [
                            (p.start_ns as f64 / 1000.0, y0),
                            (p.end_ns as f64 / 1000.0, y0 + 0.7),
                        ],
                        colour(p.what).filled(),
                    )
                }))
                .map_err(draw_err)?;
        }
        for what in ["start", "address", "data", "stop", "bus free"] {
            chart
                .draw_series(std::iter::empty::<Rectangle<(f64, f64)>>())
                .map_err(draw_err)?
                .label(what)
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 12, y + 5)], colour(what).filled())
                });
        }
        if let Some(b) = budget_us {
            chart
                .draw_series(LineSeries::new(
                    [(b, 0.0), (b, n as f64)],
                    RED.stroke_width(2),
                ))
                .map_err(draw_err)?
                .label("cycle budget")
                .legend(|(x, y)| PathElement::new([(x, y), (x + 16, y)], RED.stroke_width(2)));
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE)
            .border_style(BLACK)
            .draw()
            .map_err(draw_err)?;
        root.present().map_err(draw_err)?;
    }
    Ok(svg)
}

/// The report from `navi bus-budget --json` output.
pub fn build(input: &Path) -> Result<Report, ReportError> {
    let v = read_json(input)?;
    let joints = v["joints"]
        .as_u64()
        .filter(|j| (1..=navi_protocol::MAX_JOINTS as u64).contains(j))
        .ok_or_else(|| {
            bad(
                input,
                "\"joints\" is missing or out of range: give navi bus-budget --json output",
            )
        })? as u8;
    let clock_hz = v["clock_hz"]
        .as_u64()
        .and_then(|c| u32::try_from(c).ok())
        .ok_or_else(|| {
            bad(
                input,
                "\"clock_hz\" is missing: give navi bus-budget --json output",
            )
        })?;
    let timing = BusTiming::for_clock_hz(clock_hz).map_err(|e| bad(input, e.to_string()))?;
    let model_us = full_state_cycle_ns(joints, &timing) as f64 / 1000.0;
    if let Some(c) = v["cycle_us"].as_f64() {
        if (c - model_us).abs() > 0.05 {
            return Err(bad(
                input,
                format!("cycle_us {c} is not the timing model's {model_us} us at {clock_hz} Hz and {joints} joints: run navi bus-budget --json again with this navi"),
            ));
        }
    }
    let budget_us = v["budget_us"]
        .as_f64()
        .filter(|b| b.is_finite() && *b > 0.0);
    let rows = cycle(joints, &timing);
    Ok(Report {
        title: "Bus cycle report".into(),
        summary: vec![
            format!("{joints} joints at {} kHz: one full-state cycle takes {model_us:.1} us on the wire", clock_hz / 1000),
            match budget_us {
                Some(b) => format!("budget {b:.1} us: {}", if model_us <= b { "within" } else { "over" }),
                None => "no budget in the input".into(),
            },
            "not modelled: clock stretching, rise/fall times beyond the clock period, the master's software gaps".into(),
        ],
        table: None,
        figures: vec![Figure {
            name: "cycle",
            caption: "Transactions of one cycle, split into START, address, data, STOP and bus-free phases".into(),
            svg: figure(&rows, budget_us)?,
        }],
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phases_add_up_to_the_models_transaction_time() {
        for tx in [
            Transaction::write(3),
            Transaction::read(4),
            Transaction::write_read(1, 2),
        ] {
            let p = phases(&BusTiming::FAST, &tx, 100);
            assert_eq!(
                p.last().unwrap().end_ns - 100,
                BusTiming::FAST.transaction_time_ns(&tx),
                "{tx:?}"
            );
        }
        let c = cycle(6, &BusTiming::FAST);
        assert_eq!(
            c.last().unwrap().1.last().unwrap().end_ns,
            full_state_cycle_ns(6, &BusTiming::FAST)
        );
    }
}
