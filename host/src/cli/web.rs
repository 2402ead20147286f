//! `navi web`: the live view in a browser (host/src/web/). It attaches to
//! the running arm server; when none answers on the socket it starts one
//! in-process on the same socket, exactly as `navi serve` would (the
//! chain master on --port or a detected one, else the emulated arm), so
//! other `navi` commands share the arm with the page while it runs.

use std::net::SocketAddr;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};

use super::sim::{sim_config, ServeArgs, SimArgs};
use super::Context;
use crate::server::{default_socket_path, is_live, serve, ArmSource, ServeOptions};
use crate::web::{check_listen, WebOptions};

/// Longest wait for an in-process arm server to accept clients.
const SERVER_START_WAIT: Duration = Duration::from_secs(30);

/// Arguments of `navi web`.
#[derive(Debug, clap::Args)]
pub struct WebArgs {
    /// Address to listen on. Anything but loopback needs --token.
    #[arg(long, default_value = "127.0.0.1:8080")]
    pub listen: SocketAddr,
    /// Access token (16..128 URL-safe characters): every API request and
    /// the WebSocket must carry it; open the page as http://HOST:PORT/?token=T.
    #[arg(long)]
    pub token: Option<String>,
    /// When no arm server runs: start the in-process one on the emulated
    /// arm even when a chain master is attached.
    #[arg(long)]
    pub emulated: bool,
    /// Seed of the emulated arm (in-process server only).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Joints of the emulated arm (in-process server only).
    #[arg(long, default_value_t = 6, value_parser = clap::value_parser!(u8).range(1..=6))]
    pub joints: u8,
    /// Show the CT view of a synthetic phantom with this seed.
    #[arg(long, value_name = "SEED", conflicts_with = "ct")]
    pub phantom: Option<u64>,
    /// Show the CT view of the DICOM series in DIR.
    #[arg(long, value_name = "DIR")]
    pub ct: Option<std::path::PathBuf>,
    /// Diameter of the skin markers the CT view detects, mm.
    #[arg(long, default_value_t = crate::web::ct::DEFAULT_MARKER_DIAMETER_MM)]
    pub marker_diameter_mm: f64,
    /// CT-to-robot registration (`navi register --json` output): needed to
    /// plan from points picked on the CT slices.
    #[arg(long, value_name = "FILE")]
    pub registration: Option<std::path::PathBuf>,
}

pub fn run_web(args: &WebArgs, ctx: &Context) -> anyhow::Result<()> {
    // Refuse a bad --listen/--token before touching the arm.
    check_listen(args.listen, args.token.as_deref())?;
    let registration = args
        .registration
        .as_deref()
        .map(crate::workflow::ct::Registration::load)
        .transpose()?;
    let ct_source = match (&args.phantom, &args.ct) {
        (Some(seed), _) => Some(crate::web::ct::CtSource::Phantom { seed: *seed }),
        (None, Some(dir)) => Some(crate::web::ct::CtSource::Dir(dir.clone())),
        (None, None) => None,
    };
    let ct = ct_source
        .map(|s| {
            let _spinner =
                crate::report::progress::Progress::spinner("loading the CT series", ctx.json);
            crate::web::ct::load(&s, args.marker_diameter_mm)
        })
        .transpose()
        .map_err(|e| anyhow::anyhow!("navi web: {e}"))?;
    let limits = crate::kinematics::JointLimits::from_arm_config(
        &crate::arm_config::ArmConfig::load_or_default(ctx.arm_config.as_deref())?,
    );
    let socket = ctx.server.clone().unwrap_or_else(default_socket_path);
    let stop = super::stop_on_signals("navi-web-signals")?;
    let mut server_thread = None;
    if !is_live(&socket) {
        let serve_args = ServeArgs {
            socket: Some(socket.clone()),
            emulated: args.emulated,
            seed: args.seed,
            joints: args.joints,
            faults: Vec::new(),
        };
        let port = if serve_args.emulated {
            None
        } else {
            ctx.port.clone().or_else(crate::link::find_master)
        };
        let source = match port {
            Some(p) => ArmSource::Port(p),
            None => ArmSource::Emulated(Box::new(sim_config(&SimArgs {
                seed: serve_args.seed,
                joints: serve_args.joints,
                fast: false,
                faults: Vec::new(),
            })?)),
        };
        let arm_config = crate::arm_config::ArmConfig::load_or_default(ctx.arm_config.as_deref())?;
        let opts = ServeOptions {
            socket: serve_args.socket,
            source,
            arm_config,
            stop: stop.clone(),
        };
        eprintln!(
            "navi web: no arm server on {}; starting one in-process",
            socket.display()
        );
        let handle = std::thread::Builder::new()
            .name("navi-web-serve".into())
            .spawn(move || serve(opts))?;
        let t0 = Instant::now();
        while !is_live(&socket) {
            if handle.is_finished() {
                return match handle.join() {
                    Ok(Err(e)) => Err(e).context("the in-process arm server did not start"),
                    _ => bail!("the in-process arm server stopped at start"),
                };
            }
            if t0.elapsed() > SERVER_START_WAIT {
                stop.store(true, Ordering::Relaxed);
                bail!(
                    "the in-process arm server did not accept clients within {} s",
                    SERVER_START_WAIT.as_secs()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        server_thread = Some(handle);
    }
    let token_query = args
        .token
        .as_ref()
        .map(|t| format!("?token={t}"))
        .unwrap_or_default();
    let web = crate::web::run(WebOptions {
        listen: args.listen,
        token: args.token.clone(),
        server_socket: socket,
        stop: stop.clone(),
        on_listening: Box::new(move |addr| {
            // A line for people and scripts, after the server's `socket`.
            println!("web http://{addr}/{token_query}");
        }),
        ct,
        registration,
        limits,
        model: crate::kinematics::NaviModel::nominal(),
    });
    // The web view ended (signal or error): an in-process server locks the arm.
    stop.store(true, Ordering::Relaxed);
    if let Some(h) = server_thread {
        match h.join() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => eprintln!("navi web: arm server: {e}"),
            Err(_) => eprintln!("navi web: the arm server thread panicked"),
        }
    }
    web?;
    Ok(())
}
