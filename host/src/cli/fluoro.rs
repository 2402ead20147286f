//! `navi fluoro`: camera calibration from images of a circle board and the
//! synthetic board renders that test it (navi-fluoro, issue 12). All logic
//! lives in the `navi_fluoro` crate; this file parses and prints.

use super::Context;
use anyhow::Context as _;
use navi_fluoro::board::Pattern;
use navi_fluoro::calib::{calibrate_dir, CalibOptions};
use navi_fluoro::camera::Camera;
use navi_fluoro::render::{render_to_dir, RenderConfig};
use std::path::PathBuf;

/// Arguments of `navi fluoro`.
#[derive(Debug, clap::Args)]
pub struct FluoroArgs {
    #[command(subcommand)]
    pub command: FluoroCommand,
}

/// `navi fluoro` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum FluoroCommand {
    /// Calibrate a camera from PNG images of a circle-grid board: K,
    /// radial/tangential/prism distortion, one board pose per image.
    Calibrate(CalibrateArgs),
    /// Render synthetic board images (with truth.json) through a camera.
    Render(RenderArgs),
    /// Camera from a 3D object (DLT, >= 6 known points, Hartley
    /// normalisation): K, R, C and a camera file.
    Dlt(super::fluoro_stereo::DltArgs),
    /// The epipolar line in view b of a point picked in view a.
    Epiline(super::fluoro_stereo::EpilineArgs),
    /// A point picked in two views, triangulated (linear, then optimal).
    Triangulate(super::fluoro_stereo::TriangulateArgs),
}

/// Arguments of `navi fluoro calibrate`.
#[derive(Debug, clap::Args)]
pub struct CalibrateArgs {
    /// Folder of 8/16-bit grey PNG images of the board (all the same size).
    #[arg(long)]
    pub images: PathBuf,
    /// Board: circles:COLSxROWS:PITCH_MM (symmetric grid, dark circles on light).
    #[arg(long)]
    pub pattern: Pattern,
    /// Write the camera file here too.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Control-point refinement passes (thesis 4.3); 0 uses the centroids.
    #[arg(long, default_value_t = 3)]
    pub refine_passes: usize,
    /// Keep the skew at 0 instead of estimating it.
    #[arg(long)]
    pub no_skew: bool,
    /// Keep the r^2 decentring terms p2, p3 at 0 (with --no-skew: OpenCV's
    /// k1 k2 k3 p1 p2 s1 s3 model, better conditioned with few views).
    #[arg(long)]
    pub no_tangential_r2: bool,
}

/// Arguments of `navi fluoro render`.
#[derive(Debug, clap::Args)]
pub struct RenderArgs {
    /// Output folder (created): viewNN.png and truth.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the poses and the noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// True camera (image size, K, distortion); default a 640x480 bench camera.
    #[arg(long)]
    pub camera: Option<PathBuf>,
    /// Number of images.
    #[arg(long, default_value_t = 8)]
    pub views: usize,
    /// Board.
    #[arg(long, default_value = "circles:11x8:10")]
    pub pattern: Pattern,
    /// Circle radius, mm.
    #[arg(long, default_value_t = 3.0)]
    pub radius_mm: f64,
    /// Gaussian blur, pixels.
    #[arg(long, default_value_t = 0.6)]
    pub blur_px: f64,
    /// Additive Gaussian noise, fraction of full scale.
    #[arg(long, default_value_t = 0.004)]
    pub noise: f64,
    /// Write 16-bit PNGs (default 8-bit).
    #[arg(long)]
    pub sixteen_bit: bool,
}

/// Runs `navi fluoro ...`.
pub fn run(args: &FluoroArgs, ctx: &Context) -> anyhow::Result<()> {
    match &args.command {
        FluoroCommand::Calibrate(a) => calibrate(a, ctx),
        FluoroCommand::Render(a) => render(a, ctx),
        FluoroCommand::Dlt(a) => super::fluoro_stereo::dlt(a, ctx),
        FluoroCommand::Epiline(a) => super::fluoro_stereo::epiline(a, ctx),
        FluoroCommand::Triangulate(a) => super::fluoro_stereo::triangulate(a, ctx),
    }
}

fn calibrate(args: &CalibrateArgs, ctx: &Context) -> anyhow::Result<()> {
    let opts = CalibOptions {
        refine_passes: args.refine_passes,
        fit_skew: !args.no_skew,
        fit_tangential_r2: !args.no_tangential_r2,
    };
    let cal = calibrate_dir(&args.images, &args.pattern, &opts)?;
    if let Some(out) = &args.out {
        cal.camera.save(out)?;
    }
    let c = &cal.camera;
    if ctx.json {
        println!("{}", serde_json::to_string(c)?);
    } else {
        println!("images               {}", cal.views.len());
        println!("reprojection rms px  {:.4}", c.reprojection_rms_px);
        println!(
            "rms per pass px      {}",
            cal.rms_history_px
                .iter()
                .map(|r| format!("{r:.4}"))
                .collect::<Vec<_>>()
                .join(" -> ")
        );
        println!(
            "fx fy skew           {:.3} {:.3} {:.4}",
            c.K[0][0], c.K[1][1], c.K[0][1]
        );
        println!("cx cy                {:.3} {:.3}", c.K[0][2], c.K[1][2]);
        println!("radial a0..a2        {:?}", c.distortion.radial);
        println!("tangential p0..p3    {:?}", c.distortion.tangential);
        println!("prism s0 s1          {:?}", c.distortion.prism);
        for (v, r) in cal.views.iter().zip(&cal.per_view_rms_px) {
            println!("  {:<20} rms {r:.4} px", v.name);
        }
    }
    Ok(())
}

fn render(args: &RenderArgs, ctx: &Context) -> anyhow::Result<()> {
    let mut cfg = RenderConfig::bench(args.seed);
    if let Some(path) = &args.camera {
        cfg.camera = Camera::load(path)?;
    }
    anyhow::ensure!(
        (1..=100).contains(&args.views),
        "--views {} is outside 1..=100",
        args.views
    );
    anyhow::ensure!(
        args.radius_mm.is_finite()
            && args.radius_mm > 0.0
            && 2.0 * args.radius_mm < args.pattern.pitch_mm,
        "--radius-mm must be positive and below half the pitch ({} mm)",
        args.pattern.pitch_mm
    );
    anyhow::ensure!(
        args.blur_px.is_finite() && (0.0..=10.0).contains(&args.blur_px),
        "--blur-px must be in 0..=10"
    );
    anyhow::ensure!(
        args.noise.is_finite() && (0.0..=0.5).contains(&args.noise),
        "--noise must be in 0..=0.5"
    );
    cfg.views = args.views;
    cfg.pattern = args.pattern;
    cfg.radius_mm = args.radius_mm;
    cfg.blur_sigma_px = args.blur_px;
    cfg.noise_sigma = args.noise;
    cfg.sixteen_bit = args.sixteen_bit;
    let truth = render_to_dir(&cfg, &args.out)
        .with_context(|| format!("rendering into {}", args.out.display()))?;
    if ctx.json {
        println!(
            "{}",
            serde_json::json!({
                "out": args.out.display().to_string(),
                "images": truth.images,
                "pattern": truth.pattern,
                "camera": truth.camera,
            })
        );
    } else {
        println!(
            "{} images of {} in {} (truth.json beside them)",
            truth.images.len(),
            truth.pattern,
            args.out.display()
        );
    }
    Ok(())
}
