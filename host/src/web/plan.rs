//! The needle plan the live view shows and can execute. The arm server has
//! no notion of a plan (its `plan` request only times a joint move), so
//! the web server keeps the current one: posted in the robot frame
//! (`POST /api/plan`) or picked on the CT slices (`POST /api/ct/plan`,
//! mapped to the robot by the registration). Both go through
//! [`plan_from_ct`] (the robot-frame one with the identity registration),
//! so the page shows exactly what [`crate::workflow::ct::execute`] runs.
//!
//! Executing takes two requests: `execute` names the plan and gets a
//! confirmation ticket back (nothing moves); `confirm` with the same plan
//! id within [`CONFIRM_WINDOW`] moves the arm. A new plan, or a confirm
//! naming another plan, cancels the ticket.

use std::time::{Duration, Instant};

use nalgebra::{Isometry3, Vector3};
use serde_json::{json, Value};

use crate::kinematics::{JointLimits, JointVector, NaviModel};
use crate::workflow::ct::{plan_from_ct, CtPlan, RegistrationAccuracy};

/// How long an execute request waits for its confirmation.
pub const CONFIRM_WINDOW: Duration = Duration::from_secs(30);

/// The plan on show.
#[derive(Debug, Clone)]
pub struct WebPlan {
    pub id: u64,
    /// `robot` (posted in RCS) or `ct` (picked on the slices).
    pub source: &'static str,
    pub plan: CtPlan,
}

fn v3(v: &Vector3<f64>) -> [f64; 3] {
    [v.x, v.y, v.z]
}

impl WebPlan {
    /// The page's view of the plan (RCS mm, and CT mm when from CT).
    pub fn to_json(&self) -> Value {
        let p = &self.plan;
        let axis = p.needle.needle_in_rcs.rotation.column(0).into_owned();
        json!({
            "id": self.id,
            "source": self.source,
            "entry_rcs_mm": v3(&p.entry_rcs_mm),
            "target_rcs_mm": v3(&p.target_rcs_mm),
            "entry_ct_mm": (self.source == "ct").then(|| v3(&p.entry_ct_mm)),
            "target_ct_mm": (self.source == "ct").then(|| v3(&p.target_ct_mm)),
            "depth_mm": p.needle.depth_mm,
            "needle_axis_rcs": v3(&axis),
            "q_rad": p.needle.q_rad.0,
            "model_target_error_mm": p.needle.target_error_mm,
            "predicted_error": p.predicted.to_json(),
        })
    }
}

/// A point `[x, y, z]` of finite numbers from a request body.
pub fn point(v: &Value, field: &str) -> Result<[f64; 3], String> {
    let a = v[field]
        .as_array()
        .filter(|a| a.len() == 3)
        .ok_or_else(|| format!("{field} must be [x, y, z] (three numbers)"))?;
    let mut out = [0.0; 3];
    for (o, x) in out.iter_mut().zip(a) {
        *o = x
            .as_f64()
            .filter(|f| f.is_finite())
            .ok_or_else(|| format!("{field} must be three finite numbers, not {x}"))?;
    }
    Ok(out)
}

/// The plan id a body names.
pub fn plan_id(v: &Value) -> Result<u64, String> {
    v["plan_id"]
        .as_u64()
        .ok_or_else(|| "name the plan: {\"plan_id\": N} (the id the page shows)".to_string())
}

/// Plans state: the current plan and a pending confirmation.
#[derive(Debug, Default)]
pub struct Plans {
    pub current: Option<WebPlan>,
    next_id: u64,
    pending: Option<(u64, Instant)>,
}

/// What `execute` or `confirm` decided.
#[derive(Debug, Clone, PartialEq)]
pub enum Decision {
    /// Ticket issued: ask the person, then `confirm`.
    ConfirmNeeded { plan_id: u64 },
    /// Confirmed: run this plan.
    Run(Box<CtPlan>),
    /// Refused, nothing moves.
    Refused(String),
}

impl Plans {
    /// Plans entry to target (both in the frame `rcs_from_frame` maps from)
    /// from the joints `from_q_rad`, and makes it current (cancelling any
    /// pending confirmation). On refusal the current plan stays.
    #[allow(clippy::too_many_arguments)]
    pub fn create(
        &mut self,
        source: &'static str,
        rcs_from_frame: &Isometry3<f64>,
        entry_mm: [f64; 3],
        target_mm: [f64; 3],
        model: &NaviModel,
        limits: &JointLimits,
        from_q_rad: &JointVector,
        accuracy: Option<&RegistrationAccuracy>,
    ) -> Result<&WebPlan, String> {
        let plan = plan_from_ct(
            rcs_from_frame,
            &Vector3::from(entry_mm),
            &Vector3::from(target_mm),
            model,
            limits,
            from_q_rad,
            accuracy,
        )
        .map_err(|e| format!("plan refused: {e}"))?;
        self.next_id += 1;
        self.pending = None;
        Ok(self.current.insert(WebPlan {
            id: self.next_id,
            source,
            plan,
        }))
    }

    /// First request: names the plan; gives a ticket, moves nothing.
    pub fn execute(&mut self, id: u64, now: Instant) -> Decision {
        match &self.current {
            Some(p) if p.id == id => {
                self.pending = Some((id, now));
                Decision::ConfirmNeeded { plan_id: id }
            }
            Some(p) => Decision::Refused(format!(
                "plan {id} is not the current plan ({}); reload the page",
                p.id
            )),
            None => Decision::Refused("there is no plan: pick entry and target first".into()),
        }
    }

    /// Second request: the same plan id within the window runs it. Any
    /// answer uses the ticket up.
    pub fn confirm(&mut self, id: u64, now: Instant) -> Decision {
        let pending = self.pending.take();
        let current = self.current.as_ref().filter(|p| p.id == id);
        match (pending, current) {
            (Some((pid, at)), Some(p)) if pid == id && now.duration_since(at) <= CONFIRM_WINDOW => {
                Decision::Run(Box::new(p.plan.clone()))
            }
            (Some((pid, _)), Some(_)) if pid == id => Decision::Refused(format!(
                "the confirmation of plan {id} came more than {} s after execute; press Execute again",
                CONFIRM_WINDOW.as_secs()
            )),
            (Some((pid, _)), _) => Decision::Refused(format!(
                "the pending execute is for plan {pid}, not {id}; press Execute again"
            )),
            (None, _) => Decision::Refused(format!(
                "plan {id} was not asked to execute: send execute first, then confirm"
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kinematics::Pose;

    /// A plan the arm reaches: the needle point at known angles, 40 mm
    /// deep along its axis.
    fn reachable() -> ([f64; 3], [f64; 3]) {
        let pose: Pose = NaviModel::nominal()
            .tool_in_base(&JointVector([0.1, 0.2, -0.3, 0.2, 0.4, 0.1]))
            .unwrap();
        let x = pose.rotation.column(0).into_owned();
        let e = pose.translation_mm;
        let t = e + x * 40.0;
        (v3(&e), v3(&t))
    }

    fn plans_with_one() -> Plans {
        let (e, t) = reachable();
        let mut p = Plans::default();
        p.create(
            "robot",
            &Isometry3::identity(),
            e,
            t,
            &NaviModel::nominal(),
            &JointLimits::NAVI_DEFAULT,
            &JointVector([0.0; 6]),
            None,
        )
        .unwrap();
        p
    }

    #[test]
    fn execute_needs_a_confirm_naming_the_same_plan() {
        let mut p = plans_with_one();
        let t0 = Instant::now();
        // Confirm without execute: refused.
        assert!(matches!(p.confirm(1, t0), Decision::Refused(_)));
        assert_eq!(p.execute(1, t0), Decision::ConfirmNeeded { plan_id: 1 });
        // Another id: refused, and the ticket is used up.
        assert!(matches!(p.confirm(2, t0), Decision::Refused(_)));
        assert!(matches!(p.confirm(1, t0), Decision::Refused(_)));
        // In time: runs.
        p.execute(1, t0);
        assert!(matches!(
            p.confirm(1, t0 + Duration::from_secs(1)),
            Decision::Run(_)
        ));
        // Late: refused.
        p.execute(1, t0);
        assert!(matches!(
            p.confirm(1, t0 + CONFIRM_WINDOW + Duration::from_secs(1)),
            Decision::Refused(_)
        ));
        assert!(matches!(p.execute(7, t0), Decision::Refused(_)));
    }

    #[test]
    fn a_new_plan_cancels_the_pending_confirmation() {
        let mut p = plans_with_one();
        let t0 = Instant::now();
        p.execute(1, t0);
        let (e, t) = reachable();
        let id = p
            .create(
                "robot",
                &Isometry3::identity(),
                e,
                t,
                &NaviModel::nominal(),
                &JointLimits::NAVI_DEFAULT,
                &JointVector([0.0; 6]),
                None,
            )
            .unwrap()
            .id;
        assert_eq!(id, 2);
        assert!(matches!(p.confirm(1, t0), Decision::Refused(_)));
        assert!(matches!(p.confirm(2, t0), Decision::Refused(_)));
    }

    #[test]
    fn unreachable_plan_is_refused_and_keeps_the_current_one() {
        let mut p = plans_with_one();
        let r = p.create(
            "robot",
            &Isometry3::identity(),
            [5000.0, 0.0, 0.0],
            [5000.0, 0.0, 50.0],
            &NaviModel::nominal(),
            &JointLimits::NAVI_DEFAULT,
            &JointVector([0.0; 6]),
            None,
        );
        assert!(r.unwrap_err().contains("plan refused"));
        assert_eq!(p.current.as_ref().unwrap().id, 1);
        let j = p.current.as_ref().unwrap().to_json();
        assert!((j["depth_mm"].as_f64().unwrap() - 40.0).abs() < 1e-6);
        assert!(point(&json!({"a": [1, 2]}), "a").is_err());
        assert!(point(&json!({"a": [1, "x", 3]}), "a").is_err());
    }
}
