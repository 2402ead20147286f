//! `navi ct`: the CT-guided biopsy workflow (issue 11), a thin layer over
//! `navi_ct` (DICOM in, markers, phantoms) and `navi::workflow::ct` (touch
//! probe, plan and place): `receive` runs the C-STORE SCP, `info` tells what
//! a DICOM folder holds, `markers` finds the skin markers, `phantom` writes
//! a synthetic series with its ground truth, `touch` records a marker with
//! the arm as the probe, `plan` maps entry and target through a
//! registration and places the needle.

use std::io::Write;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use navi_ct::dicom::receive::{ReceiveConfig, ReceiveEvent, Receiver};

use super::Context;

/// Arguments of `navi ct`.
#[derive(Debug, clap::Args)]
pub struct CtArgs {
    #[command(subcommand)]
    pub command: CtCommand,
}

/// `navi ct` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum CtCommand {
    /// Receive CT series over DICOM (C-STORE SCP, C-ECHO): writes each
    /// instance into --out; prints `listen ADDR` first, one line per stored
    /// instance, and per association the slices of each series that arrived.
    Receive(ReceiveArgs),
    /// What a DICOM folder holds: the series, and for the chosen one its
    /// dims, spacing, orientation, HU range and transfer syntaxes.
    Info(InfoArgs),
    /// Find the spherical skin markers of a series: centres in DICOM
    /// patient coordinates (LPS, mm).
    Markers(MarkersArgs),
    /// Write a synthetic CT series (body, skin markers, table, target
    /// board with 2, 4 and 10 mm spheres) as DICOM, with truth.json beside it.
    Phantom(PhantomArgs),
    /// Strategy I: record the marker the probe tip sits in (arm passive,
    /// through `navi serve`), appended to a registration CSV.
    Touch(super::ct_workflow::TouchArgs),
    /// Map entry and target from CT to the robot through a registration,
    /// plan the needle pose; with --execute place it and lock the arm.
    Plan(super::ct_workflow::PlanArgs),
}

/// Arguments of `navi ct markers`.
#[derive(Debug, clap::Args)]
pub struct MarkersArgs {
    /// Folder of DICOM files.
    #[arg(long)]
    pub dicom: PathBuf,
    /// Series Instance UID when the folder holds several.
    #[arg(long)]
    pub series: Option<String>,
    /// Diameter of the marker spheres, mm.
    #[arg(long)]
    pub diameter_mm: f64,
    /// Also write the centres as a registration CSV (`x_mm,y_mm,z_mm`).
    #[arg(long, value_name = "FILE")]
    pub csv: Option<PathBuf>,
}

/// Arguments of `navi ct phantom`.
#[derive(Debug, clap::Args)]
pub struct PhantomArgs {
    /// Output folder (created; one file per slice, truth.json beside them).
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the noise and the layout jitter (same seed, same files).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Grid as NXxNYxNZ voxels.
    #[arg(long, default_value = "256x256x60")]
    pub dims: String,
    /// Voxel size as DXxDYxDZ mm (in-plane, then slice spacing).
    #[arg(long, default_value = "0.8x0.8x2")]
    pub spacing_mm: String,
    /// Tilt of the slice stack: rotation angle about the LPS axis given by
    /// --tilt-axis, degrees (0: axial).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub tilt_deg: f64,
    /// Axis of the tilt in LPS, e.g. 1,0,0.
    #[arg(long, default_value = "1,0,0", allow_hyphen_values = true)]
    pub tilt_axis: String,
    /// Image noise, HU (standard deviation).
    #[arg(long)]
    pub noise_hu: Option<f64>,
}

/// Arguments of `navi ct receive`.
#[derive(Debug, clap::Args)]
pub struct ReceiveArgs {
    /// Our AE title (the sender's called AE title must match).
    #[arg(long, default_value = "NAVI")]
    pub aet: String,
    /// TCP address to listen on (port 0: any free port, printed).
    #[arg(long, default_value = "127.0.0.1:11112")]
    pub listen: SocketAddr,
    /// Folder the received files are written to (created if missing).
    #[arg(long)]
    pub out: PathBuf,
    /// Stop after the association in which N instances have arrived
    /// (default: run until SIGINT/SIGTERM).
    #[arg(long)]
    pub count: Option<usize>,
    /// Largest PDU accepted, bytes.
    #[arg(long, default_value_t = 65_536)]
    pub max_pdu: u32,
    /// Longest silence of a peer inside an association, seconds.
    #[arg(long, default_value_t = 30.0)]
    pub timeout_s: f64,
}

/// Arguments of `navi ct info`.
#[derive(Debug, clap::Args)]
pub struct InfoArgs {
    /// Folder of DICOM files.
    #[arg(long)]
    pub dicom: PathBuf,
    /// Series Instance UID to load when the folder holds several.
    #[arg(long)]
    pub series: Option<String>,
}

/// Runs `navi ct ...`.
pub fn run(args: &CtArgs, ctx: &Context) -> anyhow::Result<()> {
    match &args.command {
        CtCommand::Receive(a) => receive(a, ctx),
        CtCommand::Info(a) => info(a, ctx),
        CtCommand::Markers(a) => markers(a, ctx),
        CtCommand::Phantom(a) => phantom(a, ctx),
        CtCommand::Touch(a) => super::ct_workflow::run_touch(a, ctx),
        CtCommand::Plan(a) => super::ct_workflow::run_plan(a, ctx),
    }
}

fn info(args: &InfoArgs, ctx: &Context) -> anyhow::Result<()> {
    let info = navi_ct::dicom::folder_info(&args.dicom, args.series.as_deref())?;
    if ctx.json {
        let mut v = serde_json::to_value(&info)?;
        v["decodable_transfer_syntaxes"] = navi_ct::dicom::decodable_transfer_syntaxes()
            .iter()
            .map(|(uid, name)| serde_json::json!({"uid": uid, "name": name}))
            .collect();
        println!("{v}");
    } else {
        print!("{info}");
    }
    Ok(())
}

fn receive(args: &ReceiveArgs, ctx: &Context) -> anyhow::Result<()> {
    if !(args.timeout_s.is_finite() && (0.1..=3600.0).contains(&args.timeout_s)) {
        anyhow::bail!("--timeout-s {} is outside 0.1..=3600", args.timeout_s);
    }
    let mut config = ReceiveConfig::new(&args.aet, args.listen, &args.out);
    config.count = args.count;
    config.max_pdu_bytes = args.max_pdu;
    config.timeout = Duration::from_secs_f64(args.timeout_s);
    let receiver = Receiver::bind(config)?;
    let stop = super::stop_on_signals("navi-ct-receive-signals")?;
    let json = ctx.json;
    let mut out = std::io::stdout();
    let addr = receiver.local_addr()?;
    if json {
        println!("{}", serde_json::json!({"listen": addr.to_string()}));
    } else {
        println!("listen {addr} aet {}", args.aet);
    }
    out.flush()?;
    let summaries = receiver.run(&stop, |event| {
        let line = match event {
            ReceiveEvent::Stored(s) if json => serde_json::json!({"stored": s}).to_string(),
            ReceiveEvent::Stored(s) => format!(
                "stored {} series {} ({}) -> {}",
                s.sop_instance_uid,
                s.series_uid,
                s.transfer_syntax,
                s.path.display()
            ),
            ReceiveEvent::Refused { status, reason } if json => {
                serde_json::json!({"refused": {"status": status, "reason": reason}}).to_string()
            }
            ReceiveEvent::Refused { status, reason } => {
                format!("refused C-STORE status 0x{status:04X}: {reason}")
            }
            ReceiveEvent::Rejected { peer, reason } if json => {
                serde_json::json!({"rejected": {"peer": peer, "reason": reason}}).to_string()
            }
            ReceiveEvent::Rejected { peer, reason } => {
                format!("rejected association from {peer}: {reason}")
            }
            ReceiveEvent::AssociationEnded(s) if json => {
                serde_json::json!({"association": s, "series": s.series_counts()}).to_string()
            }
            ReceiveEvent::AssociationEnded(s) => {
                let series: Vec<String> = s
                    .series_counts()
                    .iter()
                    .map(|(uid, n)| format!("{n} slices of series {uid}"))
                    .collect();
                format!(
                    "association from {} ({}) {}: {}{}{}",
                    s.calling_ae,
                    s.peer,
                    s.ended,
                    if series.is_empty() {
                        "no instances".to_string()
                    } else {
                        series.join(", ")
                    },
                    if s.refused > 0 {
                        format!(", {} refused", s.refused)
                    } else {
                        String::new()
                    },
                    if s.echoes > 0 {
                        format!(", {} C-ECHO", s.echoes)
                    } else {
                        String::new()
                    }
                )
            }
        };
        let _ = writeln!(out, "{line}");
        let _ = out.flush();
    })?;
    let stored: usize = summaries.iter().map(|s| s.stored.len()).sum();
    if !json {
        println!(
            "stopped: {stored} instances in {} associations",
            summaries.len()
        );
    }
    Ok(())
}

fn parse_triple<T: std::str::FromStr>(text: &str, sep: char, what: &str) -> anyhow::Result<[T; 3]> {
    let parts: Vec<&str> = text.split(sep).map(str::trim).collect();
    let vals: Option<Vec<T>> = parts.iter().map(|p| p.parse().ok()).collect();
    match vals {
        Some(v) if v.len() == 3 => {
            let mut it = v.into_iter();
            match (it.next(), it.next(), it.next()) {
                (Some(a), Some(b), Some(c)) => Ok([a, b, c]),
                _ => anyhow::bail!("{what} `{text}`: give three values separated by `{sep}`"),
            }
        }
        _ => anyhow::bail!("{what} `{text}`: give three values separated by `{sep}`"),
    }
}

fn markers(args: &MarkersArgs, ctx: &Context) -> anyhow::Result<()> {
    if !(args.diameter_mm.is_finite() && args.diameter_mm > 0.0) {
        anyhow::bail!(
            "--diameter-mm {} must be a positive size in mm",
            args.diameter_mm
        );
    }
    let volume = navi_ct::dicom::load_series(&args.dicom, args.series.as_deref())?;
    let params = navi_ct::markers::MarkerParams::new(args.diameter_mm);
    let found = navi_ct::markers::find_markers(&volume, &params)?;
    if let Some(path) = &args.csv {
        let mut text = String::from("x_mm,y_mm,z_mm\n");
        for m in &found {
            let c = m.center_lps_mm;
            text.push_str(&format!("{},{},{}\n", c.x, c.y, c.z));
        }
        std::fs::write(path, text)
            .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", path.display()))?;
    }
    let report = navi_ct::markers::MarkersReport::new(volume.series_uid.clone(), &found);
    if ctx.json {
        println!("{}", serde_json::to_string(&report)?);
        return Ok(());
    }
    println!(
        "series {}: {} marker(s) of {} mm",
        volume.series_uid,
        found.len(),
        args.diameter_mm
    );
    for (i, m) in found.iter().enumerate() {
        let c = m.center_lps_mm;
        println!(
            "  {}: LPS ({:.2}, {:.2}, {:.2}) mm, diameter {:.2} mm, score {:.2}",
            i + 1,
            c.x,
            c.y,
            c.z,
            m.diameter_mm,
            m.score
        );
    }
    if found.len() < 3 {
        println!("fewer than 3 markers: a registration needs at least 3 (check --diameter-mm and that the markers are inside the scan)");
    }
    Ok(())
}

fn phantom(args: &PhantomArgs, ctx: &Context) -> anyhow::Result<()> {
    use navi_ct::phantom::{generate, Orientation, PhantomSpec};
    let dims: [usize; 3] = parse_triple(&args.dims, 'x', "--dims")?;
    let spacing_mm: [f64; 3] = parse_triple(&args.spacing_mm, 'x', "--spacing-mm")?;
    let axis: [f64; 3] = parse_triple(&args.tilt_axis, ',', "--tilt-axis")?;
    let orientation = if args.tilt_deg == 0.0 {
        Orientation::Axial
    } else {
        Orientation::Rotated {
            axis_lps: axis,
            angle_deg: args.tilt_deg,
        }
    };
    let mut spec = PhantomSpec::for_grid(dims, spacing_mm, orientation);
    spec.seed = args.seed;
    if let Some(n) = args.noise_hu {
        spec.noise_std_hu = n;
    }
    let (volume, truth) = generate(&spec)?;
    let meta = navi_ct::dicom::SeriesMeta {
        seed: args.seed,
        series_description: "navi phantom".into(),
        ..navi_ct::dicom::SeriesMeta::default()
    };
    let files = navi_ct::dicom::write_series(&volume, &args.out, &meta)?;
    let truth_path = args.out.join("truth.json");
    std::fs::write(&truth_path, serde_json::to_string_pretty(&truth)?)
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", truth_path.display()))?;
    if ctx.json {
        println!(
            "{}",
            serde_json::json!({"out": args.out, "slices": files.len(), "truth": truth_path,
                "series_uid": volume.series_uid})
        );
    } else {
        println!(
            "wrote {} slices to {} and the ground truth to {}",
            files.len(),
            args.out.display(),
            truth_path.display()
        );
    }
    Ok(())
}
