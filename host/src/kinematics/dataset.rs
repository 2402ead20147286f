//! Synthetic calibration datasets like the thesis's (section 2.8): a random
//! "true" robot, poses taken from a 360-hole board in the workspace, joint
//! angles from the true robot's IK, measured poses with noise. Seeded and
//! deterministic.

use super::calibration::Measurement;
use super::ik::{self, IkOptions};
use super::model::NaviModel;
use super::types::{
    rot_x, rot_y, rot_z, ErrorParams, JointLimits, JointVector, ParamKind, Pose, ERROR_PARAMS,
    PARAM_KINDS,
};
use nalgebra::{Matrix3, Vector3};

/// Small seeded generator (SplitMix64): deterministic across platforms, no
/// dependency. Not for cryptography.
#[derive(Debug, Clone)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self { state: seed }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f64 {
        let u1 = 1.0 - self.uniform(); // (0, 1]: ln is finite
        let u2 = self.uniform();
        (-2.0 * u1.ln()).sqrt() * (core::f64::consts::TAU * u2).cos()
    }

    /// Uniform integer in 0..n (n > 0; 0 when n = 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.uniform() * n as f64) as usize % n
        }
    }
}

/// A random error parameter set: lengths ~ N(0, length_sigma_mm), angles ~ N(0, angle_sigma_rad).
pub fn random_params(
    rng: &mut SplitMix64,
    length_sigma_mm: f64,
    angle_sigma_rad: f64,
) -> ErrorParams {
    let mut dk = [0.0; ERROR_PARAMS];
    for (v, kind) in dk.iter_mut().zip(PARAM_KINDS.iter()) {
        *v = rng.normal()
            * match kind {
                ParamKind::LengthMm => length_sigma_mm,
                ParamKind::AngleRad => angle_sigma_rad,
            };
    }
    ErrorParams(dk)
}

/// The calibration board: a grid of holes (thesis: 360) in a horizontal plate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Board {
    pub columns: usize,
    pub rows: usize,
    pub pitch_mm: f64,
    /// Board centre in the robot base frame.
    pub centre_mm: [f64; 3],
    /// Heights (relative to the centre) at which the board is mounted; the
    /// cube's three pin faces and the mounting levels give q1 (height) its range.
    pub levels_mm: [f64; 3],
}

/// 20 x 18 = 360 holes, 25 mm pitch, in front of the robot.
pub const THESIS_BOARD: Board = Board {
    columns: 20,
    rows: 18,
    pitch_mm: 25.0,
    centre_mm: [1250.0, 0.0, 60.0],
    levels_mm: [-150.0, 0.0, 150.0],
};

impl Board {
    pub fn holes(&self) -> usize {
        self.columns * self.rows
    }

    /// Centre of hole `i` (row-major) at mounting level `level`.
    pub fn hole_mm(&self, i: usize, level: usize) -> Vector3<f64> {
        let (c, r) = (i % self.columns.max(1), i / self.columns.max(1));
        let x = (c as f64 - (self.columns as f64 - 1.0) / 2.0) * self.pitch_mm;
        let y = (r as f64 - (self.rows as f64 - 1.0) / 2.0) * self.pitch_mm;
        let z = self.levels_mm.get(level).copied().unwrap_or(0.0);
        Vector3::new(
            self.centre_mm[0] + x,
            self.centre_mm[1] + y,
            self.centre_mm[2] + z,
        )
    }
}

/// What to generate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DatasetSpec {
    pub seed: u64,
    pub poses: usize,
    pub board: Board,
    /// Per-axis measurement noise (thesis setup: 0.05 mm).
    pub position_noise_mm: f64,
    /// Per-axis orientation noise (0.01 deg).
    pub rotation_noise_rad: f64,
    /// Spread of the true parameters.
    pub length_sigma_mm: f64,
    pub angle_sigma_rad: f64,
    /// Largest tilt of the tool away from its home orientation, per axis.
    pub max_tilt_rad: f64,
    pub with_rotation: bool,
}

impl Default for DatasetSpec {
    fn default() -> Self {
        Self {
            seed: 1,
            poses: 180,
            board: THESIS_BOARD,
            position_noise_mm: 0.05,
            rotation_noise_rad: 0.01f64.to_radians(),
            length_sigma_mm: 0.5,
            angle_sigma_rad: 0.2f64.to_radians(),
            max_tilt_rad: 30f64.to_radians(),
            with_rotation: true,
        }
    }
}

/// A generated dataset: the true parameters, the calibration measurements and
/// held-out poses (different holes) with their noise-free true positions.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub true_params: ErrorParams,
    pub measurements: Vec<Measurement>,
    pub held_out: Vec<Measurement>,
    /// Noise-free tool positions of `held_out` on the true robot.
    pub held_out_true_mm: Vec<Vector3<f64>>,
}

/// Generates `spec.poses` calibration poses and as many held-out poses.
pub fn generate(spec: &DatasetSpec, limits: &JointLimits) -> Dataset {
    let mut rng = SplitMix64::new(spec.seed);
    let true_params = random_params(&mut rng, spec.length_sigma_mm, spec.angle_sigma_rad);
    let truth = NaviModel::new(&true_params);
    let home = NaviModel::nominal()
        .tool_in_base(&JointVector::ZERO)
        .map(|p| p.rotation)
        .unwrap_or_else(|_| Matrix3::identity());
    // Holes are drawn without replacement per level; the first half of the
    // shuffled slots calibrates, the second half is held out.
    let slots = spec.board.holes() * spec.board.levels_mm.len();
    let mut order: Vec<usize> = (0..slots).collect();
    for i in (1..order.len()).rev() {
        order.swap(i, rng.below(i + 1));
    }
    let mut measurements = Vec::with_capacity(spec.poses);
    let mut held_out = Vec::with_capacity(spec.poses);
    let mut held_out_true_mm = Vec::with_capacity(spec.poses);
    let opts = IkOptions::default();
    for slot in order {
        if held_out.len() >= spec.poses {
            break;
        }
        let hole = spec
            .board
            .hole_mm(slot % spec.board.holes(), slot / spec.board.holes());
        let t = spec.max_tilt_rad;
        let yaw = (rng.uniform() * 2.0 - 1.0) * std::f64::consts::FRAC_PI_2;
        let rotation = rot_z(yaw)
            * home
            * rot_x((rng.uniform() * 2.0 - 1.0) * t)
            * rot_y((rng.uniform() * 2.0 - 1.0) * t);
        let tool_in_base = Pose::new(rotation, hole);
        let Ok(solution) = ik::solve_best(&truth, &tool_in_base, limits, &opts) else {
            continue;
        };
        let noisy_position =
            hole + Vector3::new(rng.normal(), rng.normal(), rng.normal()) * spec.position_noise_mm;
        let noise_rot =
            Vector3::new(rng.normal(), rng.normal(), rng.normal()) * spec.rotation_noise_rad;
        let noisy_rotation =
            nalgebra::Rotation3::from_scaled_axis(noise_rot).into_inner() * rotation;
        let m = Measurement {
            q_rad: solution.q_rad,
            position_mm: noisy_position,
            rotation: spec.with_rotation.then_some(noisy_rotation),
        };
        if measurements.len() < spec.poses {
            measurements.push(m);
        } else {
            held_out.push(m);
            held_out_true_mm.push(hole);
        }
    }
    Dataset {
        true_params,
        measurements,
        held_out,
        held_out_true_mm,
    }
}

/// Writes measurements as the CSV of `navi calibrate` (header included).
pub fn to_csv(measurements: &[Measurement]) -> String {
    let with_rotation = measurements.iter().all(|m| m.rotation.is_some());
    let mut s = String::from("q1_rad,q2_rad,q3_rad,q4_rad,q5_rad,q6_rad,x_mm,y_mm,z_mm");
    if with_rotation {
        s.push_str(",qw,qx,qy,qz");
    }
    s.push('\n');
    for m in measurements {
        let mut fields: Vec<String> = m.q_rad.0.iter().map(|v| format!("{v:.12}")).collect();
        fields.extend(m.position_mm.iter().map(|v| format!("{v:.6}")));
        if let (true, Some(r)) = (with_rotation, m.rotation) {
            let q = nalgebra::UnitQuaternion::from_matrix(&r);
            fields.extend([q.w, q.i, q.j, q.k].iter().map(|v| format!("{v:.12}")));
        }
        s.push_str(&fields.join(","));
        s.push('\n');
    }
    s
}
