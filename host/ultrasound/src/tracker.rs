//! The tracking pipeline of thesis 3.4 (Algorithm 3 then Algorithm 4), one
//! call per frame: crop around the predicted centre (side `2 (d + r_max)`,
//! `d` the largest motion per frame, 10 mm), threshold at the mean of the
//! non-zero pixels, Gaussian smoothing, gradient, circle Hough over the
//! radius interval, then the constant-acceleration Kalman filter.
//!
//! Track states (one transition, in [`Tracker::process`]):
//! - `Searching`: no track; the whole image is searched (coarse to fine,
//!   see `Tracker::search`); a detection starts the track and initialises
//!   the filter.
//! - `Tracking { missed }`: the crop is centred on the filter's prediction
//!   for this frame; each frame without a detection (dropout, lost contact,
//!   low support) counts a miss, the filter coasts on its prediction and the
//!   crop grows by `d` per miss (the structure may have moved `d` per frame);
//!   after `max_missed` consecutive misses the track is dropped
//!   (`Searching`, filter reset): re-acquisition on the whole image.

use crate::gaussian;
use crate::gradient::Gradient;
use crate::hough::{self, Circle, HoughParams};
use crate::image::{GreyImage, Rect};
use crate::kalman::{CentreFilter, KalmanParams};
use crate::threshold;
use std::fmt;

/// The thesis's motion limit per frame (Table 3.1, "10 mm").
pub const MOTION_PER_FRAME_MM: f64 = 10.0;

/// Parameters of the tracker.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerParams {
    /// Radius interval (pixels).
    pub r_min_px: f64,
    pub r_max_px: f64,
    /// Largest motion of the structure between two frames (pixels): `d`.
    pub motion_px_per_frame: f64,
    /// Sigma of the image smoothing (pixels; the thesis's sigma 1).
    pub gaussian_sigma_px: f32,
    /// Hough details other than the radius interval (which comes from above).
    pub edge_factor: f32,
    pub accumulator_sigma_px: f32,
    pub min_support: f64,
    /// Consecutive frames without detection before the track is dropped.
    pub max_missed: u32,
    pub kalman: KalmanParams,
}

/// Why tracker parameters were refused.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum ParamError {
    /// Radius interval empty, not positive or not finite.
    BadRadius { r_min: f64, r_max: f64 },
    /// Pixel size not positive or not finite.
    BadPixelSize { pixel_mm: f64 },
    /// A smoothing sigma, motion bound or filter variance that is not positive.
    NotPositive { what: &'static str, value: f64 },
}

impl fmt::Display for ParamError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BadRadius { r_min, r_max } => write!(
                f,
                "radius interval {r_min}..{r_max} refused: give 0 < R1 <= R2 (e.g. --radius-mm 4,6)"
            ),
            Self::BadPixelSize { pixel_mm } => {
                write!(
                    f,
                    "pixel size {pixel_mm} mm refused: give a positive --pixel-mm"
                )
            }
            Self::NotPositive { what, value } => {
                write!(f, "{what} = {value} refused: it must be positive")
            }
        }
    }
}

impl std::error::Error for ParamError {}

impl TrackerParams {
    /// The thesis's parameters for a radius interval in mm and a pixel size:
    /// `d` = 10 mm, sigma 1 px, Q = 0.1, R = 1.
    pub fn from_mm(r_min_mm: f64, r_max_mm: f64, pixel_mm: f64) -> Result<Self, ParamError> {
        if !(pixel_mm > 0.0 && pixel_mm.is_finite()) {
            return Err(ParamError::BadPixelSize { pixel_mm });
        }
        let p = Self {
            r_min_px: r_min_mm / pixel_mm,
            r_max_px: r_max_mm / pixel_mm,
            motion_px_per_frame: MOTION_PER_FRAME_MM / pixel_mm,
            gaussian_sigma_px: 1.0,
            edge_factor: HoughParams::default().edge_factor,
            accumulator_sigma_px: 1.0,
            min_support: HoughParams::default().min_support,
            max_missed: 5,
            kalman: KalmanParams::default(),
        };
        p.check()?;
        if !(r_min_mm > 0.0 && r_min_mm <= r_max_mm && r_max_mm.is_finite()) {
            return Err(ParamError::BadRadius {
                r_min: r_min_mm,
                r_max: r_max_mm,
            });
        }
        Ok(p)
    }

    /// Checks every field.
    pub fn check(&self) -> Result<(), ParamError> {
        if !(self.r_min_px > 0.0 && self.r_min_px <= self.r_max_px && self.r_max_px.is_finite()) {
            return Err(ParamError::BadRadius {
                r_min: self.r_min_px,
                r_max: self.r_max_px,
            });
        }
        for (what, value) in [
            ("motion per frame (px)", self.motion_px_per_frame),
            ("gaussian sigma (px)", f64::from(self.gaussian_sigma_px)),
            (
                "accumulator sigma (px)",
                f64::from(self.accumulator_sigma_px),
            ),
            ("edge factor", f64::from(self.edge_factor)),
            ("process variance", self.kalman.process_var),
            ("measurement variance", self.kalman.measurement_var),
            ("frame period (s)", self.kalman.frame_period_s),
        ] {
            if !(value > 0.0 && value.is_finite()) {
                return Err(ParamError::NotPositive { what, value });
            }
        }
        Ok(())
    }

    fn hough(&self) -> HoughParams {
        HoughParams {
            r_min_px: self.r_min_px,
            r_max_px: self.r_max_px,
            r_step_px: 1.0,
            edge_factor: self.edge_factor,
            accumulator_sigma_px: self.accumulator_sigma_px,
            min_support: self.min_support,
        }
    }
}

/// Track state (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(tag = "state", rename_all = "snake_case")]
pub enum TrackState {
    Searching,
    Tracking { missed: u32 },
}

/// Why a frame has no detection.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(tag = "reason", rename_all = "snake_case")]
pub enum NoDetection {
    /// Every pixel of the searched region is zero (dropout, no contact).
    EmptyImage,
    /// No gradient at all after thresholding and smoothing.
    NoEdges,
    /// The best candidate's edges cover too few sectors of its circle (the
    /// candidate is given, full-image pixels, for inspection only).
    LowSupport {
        support: f64,
        center_px: [f64; 2],
        radius_px: f64,
    },
}

/// The result of one frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct FrameResult {
    /// The measured circle (full-image pixels), `None` when not detected.
    pub detection: Option<Circle>,
    /// Why there is no detection (`None` when there is one).
    pub no_detection: Option<NoDetection>,
    /// Kalman estimate: filtered when detected, predicted when coasting,
    /// `None` while searching without a track.
    pub filtered_center_px: Option<[f64; 2]>,
    /// State after this frame.
    pub state: TrackState,
    /// Region searched in this frame.
    pub roi: Rect,
}

/// The tracker: reusable buffers, the filter and the track state.
#[derive(Debug)]
pub struct Tracker {
    params: TrackerParams,
    state: TrackState,
    filter: CentreFilter,
    kernel: Vec<f32>,
    work: Vec<f32>,
    scratch: Vec<f32>,
    grad: Gradient,
    hough_ws: hough::Workspace,
}

impl Tracker {
    pub fn new(params: TrackerParams) -> Result<Self, ParamError> {
        params.check()?;
        Ok(Self {
            params,
            state: TrackState::Searching,
            filter: CentreFilter::new(params.kalman),
            kernel: gaussian::kernel(params.gaussian_sigma_px),
            work: Vec::new(),
            scratch: Vec::new(),
            grad: Gradient::default(),
            hough_ws: hough::Workspace::default(),
        })
    }

    pub fn params(&self) -> &TrackerParams {
        &self.params
    }

    pub fn state(&self) -> TrackState {
        self.state
    }

    /// Drops the track (next frame searches the whole image).
    pub fn reset(&mut self) {
        self.state = TrackState::Searching;
        self.filter.reset();
    }

    /// Region to search at `t_s`: the crop around the prediction while
    /// tracking, the whole image otherwise.
    fn roi(&self, img: &GreyImage, t_s: f64) -> Rect {
        let full = Rect::full(img.width(), img.height());
        let TrackState::Tracking { missed } = self.state else {
            return full;
        };
        let Some([u, v]) = self.filter.peek(t_s) else {
            return full;
        };
        if !(u.is_finite() && v.is_finite()) {
            return full;
        }
        // Keep the crop centre inside the image: a coasting prediction may
        // leave it, the structure cannot have.
        let u = u.clamp(0.0, img.width() as f64 - 1.0);
        let v = v.clamp(0.0, img.height() as f64 - 1.0);
        let d = self.params.motion_px_per_frame * f64::from(missed + 1);
        let side = 2.0 * (d + self.params.r_max_px);
        Rect::around(u, v, side, img.width(), img.height())
    }

    /// Threshold, smoothing, gradient and Hough on `roi`; circle in
    /// full-image pixels.
    fn measure(&mut self, img: &GreyImage, roi: Rect, scale: f64) -> Result<Circle, NoDetection> {
        let (w, h) = (roi.width, roi.height);
        self.work.clear();
        for v in roi.v0..roi.v0 + h {
            let s = roi.u0 + img.width() * v;
            self.work.extend_from_slice(&img.pixels()[s..s + w]);
        }
        threshold::threshold_at_nonzero_mean(&mut self.work).ok_or(NoDetection::EmptyImage)?;
        gaussian::blur(&mut self.work, w, h, &self.kernel, &mut self.scratch);
        self.grad.compute(&self.work, w, h);
        let mut hp = self.params.hough();
        hp.r_min_px /= scale;
        hp.r_max_px /= scale;
        let c =
            hough::detect(&self.grad, w, h, &hp, &mut self.hough_ws).ok_or(NoDetection::NoEdges)?;
        let center_px = [
            c.center_px[0] + roi.u0 as f64,
            c.center_px[1] + roi.v0 as f64,
        ];
        if c.support < hp.min_support {
            return Err(NoDetection::LowSupport {
                support: c.support,
                center_px,
                radius_px: c.radius_px,
            });
        }
        Ok(Circle { center_px, ..c })
    }

    /// [`Self::measure`], coarse to fine when the region is much larger
    /// than a tracking crop and the circle large enough (radius >= 12 px):
    /// the search runs on the region downsampled 2x (2x2 means, radii
    /// halved), then the full-resolution pipeline runs on a crop of side
    /// `2 (r_max + margin)` around the coarse centre, which also decides
    /// the support. A quarter of the pixels for the same sub-pixel result:
    /// full-image searches (first frame, re-acquisition) are as fast as
    /// tracking frames.
    fn search(&mut self, img: &GreyImage, roi: Rect) -> Result<Circle, NoDetection> {
        let crop_side = 2.0 * (self.params.motion_px_per_frame + self.params.r_max_px);
        let big = (roi.width * roi.height) as f64 > 1.5 * crop_side * crop_side;
        if !big || self.params.r_min_px < 12.0 || roi.width < 8 || roi.height < 8 {
            return self.measure(img, roi, 1.0);
        }
        let (w2, h2) = (roi.width / 2, roi.height / 2);
        let mut px = Vec::with_capacity(w2 * h2);
        let full = img.pixels();
        for j in 0..h2 {
            let r0 = roi.u0 + img.width() * (roi.v0 + 2 * j);
            let r1 = r0 + img.width();
            for i in 0..w2 {
                let (a, b) = (r0 + 2 * i, r1 + 2 * i);
                px.push(0.25 * (full[a] + full[a + 1] + full[b] + full[b + 1]));
            }
        }
        let Ok(small) = GreyImage::from_pixels(w2, h2, px) else {
            return self.measure(img, roi, 1.0);
        };
        let coarse = match self.measure(&small, Rect::full(w2, h2), 2.0) {
            Ok(c) => c.center_px,
            Err(NoDetection::LowSupport { center_px, .. }) => center_px,
            Err(e) => return Err(e),
        };
        let u = roi.u0 as f64 + 2.0 * coarse[0] + 0.5;
        let v = roi.v0 as f64 + 2.0 * coarse[1] + 0.5;
        let margin = (0.25 * self.params.r_max_px).max(6.0);
        let fine = Rect::around(
            u,
            v,
            2.0 * (self.params.r_max_px + margin),
            img.width(),
            img.height(),
        );
        self.measure(img, fine, 1.0)
    }

    /// Processes one frame taken at `t_s` (seconds, any origin, increasing).
    pub fn process(&mut self, img: &GreyImage, t_s: f64) -> FrameResult {
        let roi = self.roi(img, t_s);
        let measured = self.search(img, roi);
        // The one transition of the track state.
        let (state, filtered) = match (self.state, &measured) {
            // A detection starts or continues the track.
            (_, Ok(c)) => (
                TrackState::Tracking { missed: 0 },
                Some(self.filter.update(c.center_px, t_s)),
            ),
            // Nothing while searching: keep searching.
            (TrackState::Searching, Err(_)) => (TrackState::Searching, None),
            // A miss while tracking: coast, or drop the track after too many.
            (TrackState::Tracking { missed }, Err(_)) => {
                if missed + 1 > self.params.max_missed {
                    self.filter.reset();
                    (TrackState::Searching, None)
                } else {
                    (
                        TrackState::Tracking { missed: missed + 1 },
                        self.filter.predict(t_s),
                    )
                }
            }
        };
        self.state = state;
        FrameResult {
            detection: measured.ok(),
            no_detection: measured.err(),
            filtered_center_px: filtered,
            state,
            roi,
        }
    }
}
