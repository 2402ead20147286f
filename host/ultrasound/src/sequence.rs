//! Image sequences on disk (a folder of PNG frames, in name order) and the
//! per-frame JSON record of `navi us track`, plus the figures used to judge
//! a track: centre error against truth and jitter (RMS of the frame-to-frame
//! second differences, which is zero for any constant-velocity motion and so
//! measures noise, not motion).

use crate::image::ImageError;
use crate::tracker::FrameResult;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// The PNG files of `dir` (extension `png`, any case), sorted by name.
pub fn png_frames(dir: &Path) -> Result<Vec<PathBuf>, ImageError> {
    let io = |source| ImageError::Io {
        path: dir.display().to_string(),
        source,
    };
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")))
        .collect();
    files.sort();
    Ok(files)
}

/// The JSON record of one frame: `{"frame", "center_px", "radius_px",
/// "filtered_center_px", "support", "state", "no_detection"}`; without a
/// detection `center_px` and `radius_px` are `null` and `no_detection` says
/// why; `filtered_center_px` is the Kalman prediction while coasting and
/// `null` when there is no track.
pub fn frame_json(frame: usize, r: &FrameResult) -> Value {
    let round = |x: f64| (x * 1000.0).round() / 1000.0;
    json!({
        "frame": frame,
        "center_px": r.detection.map(|c| [round(c.center_px[0]), round(c.center_px[1])]),
        "radius_px": r.detection.map(|c| round(c.radius_px)),
        "support": r.detection.map(|c| round(c.support)),
        "filtered_center_px": r.filtered_center_px.map(|c| [round(c[0]), round(c[1])]),
        "state": r.state,
        "no_detection": r.no_detection,
    })
}

/// Centre error statistics (pixels) over the frames where both exist.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ErrorStats {
    pub n: usize,
    pub mean_px: f64,
    pub rms_px: f64,
    pub max_px: f64,
}

/// Error of `track` against `truth` (frame by frame; `None`s skipped).
pub fn error_stats(track: &[Option<[f64; 2]>], truth: &[Option<[f64; 2]>]) -> ErrorStats {
    let errs: Vec<f64> = track
        .iter()
        .zip(truth)
        .filter_map(|(a, b)| Some((a.as_ref()?, b.as_ref()?)))
        .map(|(a, b)| (a[0] - b[0]).hypot(a[1] - b[1]))
        .collect();
    let n = errs.len();
    let nf = n.max(1) as f64;
    ErrorStats {
        n,
        mean_px: errs.iter().sum::<f64>() / nf,
        rms_px: (errs.iter().map(|e| e * e).sum::<f64>() / nf).sqrt(),
        max_px: errs.iter().cloned().fold(0.0, f64::max),
    }
}

/// RMS of `|x[k+1] - 2 x[k] + x[k-1]|` over every three consecutive
/// frames that all have a value (pixels).
pub fn jitter_px(track: &[Option<[f64; 2]>]) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for w in track.windows(3) {
        if let [Some(a), Some(b), Some(c)] = w {
            let du = c[0] - 2.0 * b[0] + a[0];
            let dv = c[1] - 2.0 * b[1] + a[1];
            sum += du * du + dv * dv;
            n += 1;
        }
    }
    if n == 0 {
        0.0
    } else {
        (sum / n as f64).sqrt()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jitter_ignores_constant_velocity_and_gaps() {
        let line: Vec<_> = (0..10).map(|k| Some([k as f64, 2.0 * k as f64])).collect();
        assert_eq!(jitter_px(&line), 0.0);
        let zig = vec![Some([0.0, 0.0]), Some([1.0, 0.0]), Some([0.0, 0.0]), None];
        assert!((jitter_px(&zig) - 2.0).abs() < 1e-12);
        let e = error_stats(
            &[Some([3.0, 4.0]), None],
            &[Some([0.0, 0.0]), Some([1.0, 1.0])],
        );
        assert_eq!((e.n, e.mean_px, e.max_px), (1, 5.0, 5.0));
    }
}
