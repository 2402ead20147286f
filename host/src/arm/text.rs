//! Unsolicited master messages as sentences a person can act on, and wall
//! times as UTC dates (without a date-time dependency).

use std::time::SystemTime;

use navi_protocol::i2c::FaultCode;
use navi_protocol::link::MasterToHost;

/// `t` as `2026-12-15 15:04:05.123 UTC`.
pub fn format_wall_time(t: SystemTime) -> String {
    let d = t.duration_since(SystemTime::UNIX_EPOCH).unwrap_or_default();
    let secs = d.as_secs();
    let (h, m, s) = ((secs / 3600) % 24, (secs / 60) % 60, secs % 60);
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = (secs / 86_400) as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02} {h:02}:{m:02}:{s:02}.{:03} UTC",
        d.subsec_millis()
    )
}

/// When master time `us` happened: a date if `to_wall` knows, else the
/// master clock.
fn when(us: u64, to_wall: &impl Fn(u64) -> Option<SystemTime>) -> String {
    match to_wall(us) {
        Some(t) => format_wall_time(t),
        None => format!("master time {:.3} s", us as f64 / 1e6),
    }
}

/// One unsolicited message as text, `None` for the routine ones.
/// `to_wall` turns master microseconds into wall time when it can.
pub fn event_text(
    msg: &MasterToHost,
    to_wall: impl Fn(u64) -> Option<SystemTime>,
) -> Option<String> {
    match msg {
        MasterToHost::WatchdogTripped {
            master_time_us,
            silent_ms,
        } => Some(format!(
            "watchdog tripped at {} after {silent_ms} ms without host frames; arm stopped and locked; run navi clear-fault",
            when(*master_time_us, &to_wall)
        )),
        MasterToHost::Fault {
            joint,
            code,
            master_time_us,
        } => {
            let what = match code {
                FaultCode::Estop => "E-stop".to_string(),
                other => format!("fault {other:?}"),
            };
            Some(format!(
                "joint {} {what} at {}; run navi clear-fault",
                joint + 1,
                when(*master_time_us, &to_wall)
            ))
        }
        MasterToHost::EstopInput {
            pressed,
            master_time_us,
        } => Some(if *pressed {
            format!(
                "E-stop button pressed at {}: arm stopped; release it, then run navi clear-fault",
                when(*master_time_us, &to_wall)
            )
        } else {
            format!("E-stop button released at {}", when(*master_time_us, &to_wall))
        }),
        // A power-up or the reset button is routine; anything else means
        // the master lost what it was doing.
        MasterToHost::MasterReset { cause } if cause.is_unexpected() => Some(format!(
            "the chain master restarted after a {} reset: the joints' own watchdogs stopped and locked any joint that was active; check navi status, then run navi clear-fault",
            match cause {
                navi_protocol::i2c::ResetCause::Watchdog => "watchdog (its firmware hung)",
                navi_protocol::i2c::ResetCause::BrownOut => "brown-out (supply dropped)",
                _ => "software (after a panic)",
            }
        )),
        MasterToHost::MasterConfigDefaults { .. } => Some(
            "the chain master's stored configuration could not be used (damaged or another format): it runs on its defaults; check `navi master-config`, then save one with `navi master-config --save`".into(),
        ),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn dates_are_utc_calendar_dates() {
        let t = SystemTime::UNIX_EPOCH + Duration::from_millis(1_797_346_245_123);
        assert_eq!(format_wall_time(t), "2026-12-15 14:50:45.123 UTC");
        assert_eq!(
            format_wall_time(SystemTime::UNIX_EPOCH + Duration::from_secs(951_782_400)),
            "2000-02-29 00:00:00.000 UTC"
        );
    }

    #[test]
    fn an_unexpected_master_reset_is_told_and_a_power_up_is_not() {
        use navi_protocol::i2c::ResetCause;
        let t = |cause| event_text(&MasterToHost::MasterReset { cause }, |_| None);
        let text = t(ResetCause::Watchdog).expect("told");
        assert!(
            text.contains("watchdog") && text.contains("clear-fault"),
            "{text}"
        );
        assert!(t(ResetCause::BrownOut).is_some());
        assert_eq!(t(ResetCause::PowerOn), None);
        assert_eq!(t(ResetCause::Pin), None);
    }

    #[test]
    fn a_watchdog_trip_says_what_it_was_and_what_to_do() {
        let msg = MasterToHost::WatchdogTripped {
            master_time_us: 5_000_000,
            silent_ms: 203,
        };
        let t = event_text(&msg, |_| None).expect("text");
        assert_eq!(
            t,
            "watchdog tripped at master time 5.000 s after 203 ms without host frames; arm stopped and locked; run navi clear-fault"
        );
    }
}
