//! `navi ct`: CT images in (issue 11). A thin layer over `navi_ct::dicom`:
//! `receive` runs the C-STORE SCP, `info` tells what a DICOM folder holds.
//! More subcommands (markers, phantom, plan, touch) join the enum below.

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
