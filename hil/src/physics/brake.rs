//! One brake/clutch unit: a small DC gear-motor (Johnson 3F2212 class)
//! turning an M6 x 1 screw that moves the slider; the shoes meet the drum at
//! slider position 0 and are then compressed (a stiff spring), so the motor
//! slows and its current climbs to the stall current: the Fig. 21 shape
//! (inrush spike, running current, steep rise at contact, stall plateau).
//!
//! Quasi-static electrics (the winding's L/R is ~0.1 ms, far below the 10 us
//! step's concern at the current scales the firmware samples):
//! `i = (V - k_e * w) / R`; mechanics `J dw/dt = k_t i - friction - spring`.
//! The screw is self-locking: the compressed shoes never drive the slider
//! back, so a unit keeps its state with the motor off.

/// H-bridge input pair -> motor drive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Drive {
    /// IN1 high, IN2 low: towards locked.
    Forward,
    /// IN1 low, IN2 high: towards released.
    Reverse,
    /// Both low: bridge off, motor free.
    Coast,
    /// Both high: motor terminals shorted (dynamic braking).
    Short,
}

impl Drive {
    /// Decodes the two H-bridge inputs.
    pub fn from_pins(in1_high: bool, in2_high: bool) -> Self {
        match (in1_high, in2_high) {
            (true, false) => Self::Forward,
            (false, true) => Self::Reverse,
            (false, false) => Self::Coast,
            (true, true) => Self::Short,
        }
    }
}

/// Parameters of one unit, output-shaft referred (after the motor's gearbox).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BrakeParams {
    /// Supply voltage across the bridge.
    pub supply_v: f64,
    /// Winding resistance (stall current = supply / R).
    pub resistance_ohm: f64,
    /// Torque / back-EMF constant at the output shaft.
    pub k_nm_per_a: f64,
    /// Output-referred inertia (sets the inrush decay, J*R/k^2 ~ 11 ms).
    pub inertia_kgm2: f64,
    /// Coulomb friction of screw and slider (sets the running current).
    pub friction_nm: f64,
    /// Viscous loss.
    pub viscous_nm_s: f64,
    /// Screw lead: slider travel per output revolution (M6 x 1).
    pub lead_mm: f64,
    /// Load torque per mm of shoe compression past contact (steep rise).
    pub contact_stiffness_nm_per_mm: f64,
    /// Compression at which the unit reaches its full holding torque.
    pub full_hold_compression_mm: f64,
    /// Holding torque on the joint when fully locked (thesis: ~19-20 N*m).
    pub holding_torque_nm: f64,
    /// Released end stop (slider position, negative = away from the drum).
    pub end_stop_mm: f64,
}

impl BrakeParams {
    /// The assumed unit: 12 V, 1 A stall, ~100 mA running, ~1 s travel for
    /// the firmware's 1 s release, 20 N*m hold.
    pub const DEFAULT: Self = Self {
        supply_v: 12.0,
        resistance_ohm: 12.0,
        k_nm_per_a: 0.4,
        inertia_kgm2: 1.5e-4,
        friction_nm: 0.04,
        viscous_nm_s: 0.0,
        lead_mm: 1.0,
        contact_stiffness_nm_per_mm: 4.0,
        full_hold_compression_mm: 0.04,
        holding_torque_nm: 20.0,
        // Just past where a 1 s release from locked ends (~-4.3 mm), so a
        // full lock from the stop stays ~1.1 s, inside the 1.5 s timeout.
        end_stop_mm: -4.5,
    };

    /// Stall current in mA (what the current reaches when the shoes are
    /// pressed or the slider sits on its end stop while driven).
    pub fn stall_ma(&self) -> f64 {
        1000.0 * self.supply_v / self.resistance_ohm
    }
}

impl Default for BrakeParams {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// Where a unit's slider starts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BrakeStart {
    /// Shoes pressed as after a normal lock.
    Locked,
    /// Slider back as after a normal 1 s release.
    Released,
    /// An explicit slider position in mm (0 = shoes touch the drum).
    AtMm(f64),
}

/// State of one unit.
#[derive(Debug, Clone)]
pub struct BrakeMotor {
    params: BrakeParams,
    /// Slider position, mm; 0 = shoes touch the drum, > 0 compressed.
    x_mm: f64,
    omega_rad_s: f64,
    current_a: f64,
    /// Fault: supply current-limited here (a brake that never reaches its
    /// threshold: the current plateaus low).
    plateau_a: Option<f64>,
}

/// Slider position after a normal lock (where the default threshold cuts):
/// about 60 % of the stall torque's compression.
const LOCKED_START_MM: f64 = 0.06;
/// Slider position after a normal 1 s release from locked.
const RELEASED_START_MM: f64 = -4.2;

impl BrakeMotor {
    /// A unit at rest in `start`.
    pub fn new(params: BrakeParams, start: BrakeStart) -> Self {
        let x_mm = match start {
            BrakeStart::Locked => LOCKED_START_MM,
            BrakeStart::Released => RELEASED_START_MM,
            BrakeStart::AtMm(x) => x,
        };
        Self {
            params,
            x_mm,
            omega_rad_s: 0.0,
            current_a: 0.0,
            plateau_a: None,
        }
    }

    /// Limits the drive current to `plateau_ma` (None = healthy).
    pub fn set_plateau_ma(&mut self, plateau_ma: Option<u16>) {
        self.plateau_a = plateau_ma.map(|ma| f64::from(ma) / 1000.0);
    }

    /// Motor current magnitude in mA (what a low-side shunt measures).
    pub fn current_ma(&self) -> f64 {
        self.current_a.abs() * 1000.0
    }

    /// Slider position in mm (0 = contact).
    pub fn slider_mm(&self) -> f64 {
        self.x_mm
    }

    /// Holding torque the unit can transmit now.
    pub fn holding_nm(&self) -> f64 {
        if self.x_mm <= 0.0 {
            return 0.0;
        }
        let frac = (self.x_mm / self.params.full_hold_compression_mm).min(1.0);
        self.params.holding_torque_nm * frac
    }

    /// Whether the motor is at rest with the bridge off (nothing to integrate).
    pub fn is_idle(&self, drive: Drive) -> bool {
        matches!(drive, Drive::Coast | Drive::Short) && self.omega_rad_s == 0.0
    }

    /// Advances by `dt_s` under `drive`.
    pub fn step(&mut self, drive: Drive, dt_s: f64) {
        let p = &self.params;
        let back_emf_v = p.k_nm_per_a * self.omega_rad_s;
        let mut i = match drive {
            Drive::Forward => (p.supply_v - back_emf_v) / p.resistance_ohm,
            Drive::Reverse => (-p.supply_v - back_emf_v) / p.resistance_ohm,
            Drive::Short => -back_emf_v / p.resistance_ohm,
            Drive::Coast => 0.0,
        };
        if let Some(limit) = self.plateau_a {
            i = i.clamp(-limit, limit);
        }
        self.current_a = i;
        let motor_nm = p.k_nm_per_a * i;
        let spring_nm = p.contact_stiffness_nm_per_mm * self.x_mm.max(0.0);
        let w = self.omega_rad_s;
        let moving_fwd = w > 0.0 || (w == 0.0 && motor_nm > p.friction_nm + spring_nm);
        let moving_rev = w < 0.0 || (w == 0.0 && motor_nm < -p.friction_nm);
        let new_w = if moving_fwd {
            // Friction and the compressed shoes oppose; never reverses by itself.
            let acc = (motor_nm - p.friction_nm - spring_nm - p.viscous_nm_s * w) / p.inertia_kgm2;
            (w + acc * dt_s).max(0.0)
        } else if moving_rev {
            // Self-locking screw: the shoe spring does not help or drive.
            let acc = (motor_nm + p.friction_nm - p.viscous_nm_s * w) / p.inertia_kgm2;
            (w + acc * dt_s).min(0.0)
        } else {
            0.0
        };
        self.omega_rad_s = new_w;
        self.x_mm += new_w * dt_s * p.lead_mm / core::f64::consts::TAU;
        if self.x_mm < p.end_stop_mm {
            self.x_mm = p.end_stop_mm;
            self.omega_rad_s = 0.0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 10e-6;

    /// Drives for `ms`, returning the current (mA) sampled every 1 ms.
    fn drive_ms(m: &mut BrakeMotor, d: Drive, ms: usize) -> Vec<f64> {
        let mut trace = Vec::with_capacity(ms);
        for _ in 0..ms {
            for _ in 0..100 {
                m.step(d, DT);
            }
            trace.push(m.current_ma());
        }
        trace
    }

    #[test]
    fn lock_current_has_the_fig21_shape() {
        let mut m = BrakeMotor::new(BrakeParams::DEFAULT, BrakeStart::Released);
        let tr = drive_ms(&mut m, Drive::Forward, 1500);
        // Inrush: close to stall current in the first millisecond.
        assert!(tr[0] > 850.0, "inrush {}", tr[0]);
        // Blanking (30 ms) covers it: below the 600 mA threshold by then.
        assert!(tr[30] < 300.0, "at 30 ms {}", tr[30]);
        // Running current while the slider travels.
        let running = tr[300];
        assert!((80.0..200.0).contains(&running), "running {running}");
        // The slider reaches the drum within the 1.5 s lock timeout, then the
        // current climbs steeply (from running to > 600 mA within 100 ms)...
        let first_600 = 30 + tr[30..].iter().position(|&c| c > 600.0).unwrap();
        assert!(
            (500..1400).contains(&first_600),
            "threshold at {first_600} ms"
        );
        let last_running = tr[..first_600].iter().rposition(|&c| c < 200.0).unwrap();
        assert!(
            first_600 - last_running < 100,
            "rise took {} ms",
            first_600 - last_running
        );
        // ...and plateaus at the stall current.
        let stall = BrakeParams::DEFAULT.stall_ma();
        assert!((tr[1499] - stall).abs() < 20.0, "stall {}", tr[1499]);
        assert!(m.holding_nm() >= 19.0);
    }

    #[test]
    fn unit_keeps_its_state_without_power_and_release_frees_the_drum() {
        let mut m = BrakeMotor::new(BrakeParams::DEFAULT, BrakeStart::Released);
        let tr = drive_ms(&mut m, Drive::Forward, 1500);
        assert!(tr.iter().any(|&c| c > 600.0));
        drive_ms(&mut m, Drive::Coast, 500);
        assert!(m.holding_nm() >= 19.0, "self-locking: still locked");
        assert_eq!(m.current_ma(), 0.0);
        // Release: reverse for 1 s (the firmware's release time).
        let rev = drive_ms(&mut m, Drive::Reverse, 1000);
        assert!(rev[0] > 850.0, "reverse inrush {}", rev[0]);
        assert!(rev[500] < 200.0, "reverse running {}", rev[500]);
        assert_eq!(m.holding_nm(), 0.0);
        assert!(m.slider_mm() < -3.0, "slider {}", m.slider_mm());
    }

    #[test]
    fn lock_from_the_end_stop_fits_the_lock_timeout() {
        let mut m = BrakeMotor::new(BrakeParams::DEFAULT, BrakeStart::AtMm(-4.5));
        let tr = drive_ms(&mut m, Drive::Forward, 1500);
        let t = 30 + tr[30..].iter().position(|&c| c > 600.0).unwrap();
        assert!(t < 1300, "threshold at {t} ms");
    }

    #[test]
    fn lock_after_release_cycle_stays_repeatable() {
        let mut m = BrakeMotor::new(BrakeParams::DEFAULT, BrakeStart::Locked);
        for cycle in 0..3 {
            drive_ms(&mut m, Drive::Reverse, 1000);
            drive_ms(&mut m, Drive::Coast, 50);
            let tr = drive_ms(&mut m, Drive::Forward, 1500);
            let t = 30 + tr[30..].iter().position(|&c| c > 600.0).unwrap();
            assert!(t < 1400, "cycle {cycle}: threshold at {t} ms");
        }
    }

    #[test]
    fn weak_brake_plateaus_below_threshold() {
        let mut m = BrakeMotor::new(BrakeParams::DEFAULT, BrakeStart::Released);
        m.set_plateau_ma(Some(300));
        let tr = drive_ms(&mut m, Drive::Forward, 2000);
        assert!(tr.iter().all(|&c| c <= 300.0 + 1e-9));
        assert!(tr[1999] > 250.0, "plateau {}", tr[1999]);
        // The plateau holds for the rest of the drive: the firmware times out.
        assert!(tr[1500..].iter().all(|&c| c > 250.0));
    }

    #[test]
    fn end_stop_on_release_gives_stall_current() {
        let mut m = BrakeMotor::new(BrakeParams::DEFAULT, BrakeStart::AtMm(-4.4));
        let tr = drive_ms(&mut m, Drive::Reverse, 200);
        assert_eq!(m.slider_mm(), BrakeParams::DEFAULT.end_stop_mm);
        assert!(tr[199] > 950.0);
    }

    #[test]
    fn drive_decodes_pins() {
        assert_eq!(Drive::from_pins(true, false), Drive::Forward);
        assert_eq!(Drive::from_pins(false, true), Drive::Reverse);
        assert_eq!(Drive::from_pins(false, false), Drive::Coast);
        assert_eq!(Drive::from_pins(true, true), Drive::Short);
    }
}
