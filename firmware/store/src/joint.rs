//! The joint's record: every CONFIGURE item as `(code, value)`, so the
//! store follows `navi_protocol::i2c::ConfigItem::ALL` and
//! `JointConfig::get`/`set` without a change here when an item is added.
//!
//! Payload (version 1): `[joint_index, count, (code, value lo, value hi) x
//! count]`. Fields that are not CONFIGURE items (brake over-current,
//! blanking...) are not stored: they come from the running firmware's
//! `JointConfig::for_joint`.

use embedded_storage::nor_flash::NorFlash;
use heapless::Vec;
use navi_joint::config::ConfigError;
use navi_joint::JointConfig;
use navi_protocol::i2c::ConfigItem;

use crate::record::{Persist, MAX_PAYLOAD_LEN};
use crate::{load, save, CorruptReason, LoadOutcome, SaveOutcome, StoreError};

/// Most items one joint record holds (the payload budget).
pub const MAX_JOINT_ITEMS: usize = (MAX_PAYLOAD_LEN - 2) / 3;

// A protocol that outgrows the record fails the build, not a save.
const _: () = assert!(ConfigItem::ALL.len() <= MAX_JOINT_ITEMS);

impl Persist for JointConfig {
    const KEY: u8 = 0x01;
    const VERSION: u8 = 1;

    fn validate(&self) -> Result<(), CorruptReason> {
        JointConfig::validate(self).map_err(CorruptReason::JointInvalid)
    }

    fn encode(&self, out: &mut [u8]) -> Option<usize> {
        let n = 2 + 3 * ConfigItem::ALL.len();
        let out = out.get_mut(..n)?;
        out[0] = self.joint_index;
        out[1] = ConfigItem::ALL.len() as u8;
        for (item, slot) in ConfigItem::ALL.iter().zip(out[2..].chunks_exact_mut(3)) {
            let v = self.get(*item).to_le_bytes();
            slot.copy_from_slice(&[item.code(), v[0], v[1]]);
        }
        Some(n)
    }

    fn decode(defaults: &Self, payload: &[u8]) -> Result<Self, CorruptReason> {
        let [index, count, pairs @ ..] = payload else {
            return Err(CorruptReason::Malformed);
        };
        if pairs.len() != 3 * usize::from(*count) {
            return Err(CorruptReason::Malformed);
        }
        if *index != defaults.joint_index {
            return Err(CorruptReason::WrongJoint {
                stored: *index,
                expected: defaults.joint_index,
            });
        }
        let mut items: Vec<(ConfigItem, u16), MAX_JOINT_ITEMS> = Vec::new();
        for pair in pairs.chunks_exact(3) {
            let item = ConfigItem::from_code(pair[0]).ok_or(CorruptReason::UnknownItem(pair[0]))?;
            if items.iter().any(|(i, _)| *i == item) {
                return Err(CorruptReason::DuplicateItem(pair[0]));
            }
            items
                .push((item, u16::from_le_bytes([pair[1], pair[2]])))
                .map_err(|_| CorruptReason::Malformed)?;
        }
        let cfg = apply_items(*defaults, &items)?;
        cfg.validate().map_err(CorruptReason::JointInvalid)?;
        Ok(cfg)
    }
}

/// Most `JointConfig::set` calls one load may spend finding an order
/// (about 1 us each on the F411: a few ms in the worst case, at boot only).
const APPLY_BUDGET: u32 = 20_000;

/// A refused item: what `JointConfig::set` said.
type Refusal = (ConfigItem, u16, ConfigError);

/// Applies `items` with `JointConfig::set`, which keeps the configuration
/// valid after every single item. The stored set is valid as a whole, but
/// one item at a time over the defaults may pass through an invalid state:
/// a range above the default maximum needs the maximum raised first; one
/// microstep per revolution with a slow speed or acceleration needs the
/// microsteps and gear ratio changed before the speed, or the speed rounds
/// to zero. The configuration after a set of items does not depend on the
/// order, so this looks for an order: repeated passes in protocol order
/// (an item refused now may fit later), and if that sticks, the same with
/// one or two items held back until the others are in (the item that
/// blocked the rest). A value that no tried order accepts is refused.
fn apply_items(
    defaults: JointConfig,
    items: &[(ConfigItem, u16)],
) -> Result<JointConfig, CorruptReason> {
    // Items already at their default need no `set`.
    let mut todo: Vec<(ConfigItem, u16), MAX_JOINT_ITEMS> = Vec::new();
    for &(item, value) in items {
        if defaults.get(item) != value {
            // Capacity: `items` holds at most MAX_JOINT_ITEMS entries.
            let _ = todo.push((item, value));
        }
    }
    let n = todo.len();
    let mut budget = APPLY_BUDGET;
    let first = match passes(defaults, &todo, 0, &mut budget) {
        Ok(cfg) => return Ok(cfg),
        Err(r) => r,
    };
    let refused = match first {
        Some((item, value, error)) => CorruptReason::JointRefused { item, value, error },
        // A dead end always has a refusal; stay total all the same.
        None => CorruptReason::Malformed,
    };
    for a in 0..n {
        for b in a..n {
            let held = (1u64 << a) | (1u64 << b);
            match passes(defaults, &todo, held, &mut budget) {
                Ok(cfg) => return Ok(cfg),
                Err(_) if budget == 0 => break,
                Err(_) => {}
            }
        }
    }
    Err(refused)
}

/// Repeated passes over `todo` in order, items in `held` (bit mask) tried
/// only in a pass where no other item was accepted; at a dead end (or out
/// of budget) the first refusal.
fn passes(
    mut cfg: JointConfig,
    todo: &[(ConfigItem, u16)],
    held: u64,
    budget: &mut u32,
) -> Result<JointConfig, Option<Refusal>> {
    let mut done: u64 = 0;
    let all: u64 = if todo.len() >= 64 {
        u64::MAX
    } else {
        (1u64 << todo.len()) - 1
    };
    let mut refusal: Option<Refusal> = None;
    while done != all {
        let mut progress = false;
        for with_held in [false, true] {
            for (i, &(item, value)) in todo.iter().enumerate() {
                let bit = 1u64 << i;
                if done & bit != 0 || (held & bit != 0) != with_held {
                    continue;
                }
                if *budget == 0 {
                    return Err(refusal);
                }
                *budget -= 1;
                match cfg.set(item, value) {
                    Ok(()) => {
                        done |= bit;
                        progress = true;
                    }
                    Err(e) => {
                        refusal.get_or_insert((item, value, e));
                    }
                }
            }
            if progress {
                break;
            }
        }
        if !progress {
            return Err(refusal);
        }
    }
    Ok(cfg)
}

/// Loads joint `index`'s configuration: the stored one, or
/// `JointConfig::for_joint(index)` with the reason. When
/// [`LoadOutcome::is_fault`] the board must latch `FaultCode::ConfigInvalid`.
pub fn load_joint<F: NorFlash>(
    flash: &mut F,
    index: u8,
) -> Result<(JointConfig, LoadOutcome), StoreError<F::Error>> {
    load(flash, JointConfig::for_joint(index))
}

/// Saves a joint configuration (refused if `cfg.validate()` fails). Only
/// with the joint Locked and the stepper disabled: see the crate docs.
pub fn save_joint<F: NorFlash>(
    flash: &mut F,
    cfg: &JointConfig,
) -> Result<SaveOutcome, StoreError<F::Error>> {
    save(flash, cfg)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn payload(cfg: &JointConfig) -> ([u8; MAX_PAYLOAD_LEN], usize) {
        let mut buf = [0u8; MAX_PAYLOAD_LEN];
        let n = cfg.encode(&mut buf).unwrap();
        (buf, n)
    }

    #[test]
    fn payload_holds_every_config_item_in_protocol_order() {
        let cfg = JointConfig::for_joint(2);
        let (buf, n) = payload(&cfg);
        assert_eq!(n, 2 + 3 * ConfigItem::ALL.len());
        assert_eq!(&buf[..2], &[2, ConfigItem::ALL.len() as u8]);
        for (k, item) in ConfigItem::ALL.iter().enumerate() {
            let p = &buf[2 + 3 * k..5 + 3 * k];
            assert_eq!(p[0], item.code());
            assert_eq!(u16::from_le_bytes([p[1], p[2]]), cfg.get(*item));
        }
    }

    #[test]
    fn a_range_above_the_default_maximum_loads_despite_item_order() {
        // Joint 0 defaults to +-60 deg; a stored range 70..80 deg (min
        // above the default max) must not be refused because MinCounts
        // comes before MaxCounts.
        let mut cfg = JointConfig::for_joint(0);
        cfg.set(ConfigItem::MaxCounts, 14_563).unwrap();
        cfg.set(ConfigItem::MinCounts, 12_743).unwrap();
        let (buf, n) = payload(&cfg);
        assert_eq!(
            JointConfig::decode(&JointConfig::for_joint(0), &buf[..n]),
            Ok(cfg)
        );
    }

    #[test]
    fn a_set_that_needs_the_gear_ratio_before_the_speed_loads() {
        // Found by the property test: greedy protocol order applies the
        // slow speed first, after which neither the gear ratio (too many
        // microsteps) nor the microsteps (speed rounds to zero) fit.
        let mut cfg = JointConfig::for_joint(0);
        cfg.set(ConfigItem::MicrostepsPerRev, 1).unwrap();
        cfg.set(ConfigItem::GearRatio, 109).unwrap();
        cfg.set(ConfigItem::MaxSpeedCountsPerS, 301).unwrap();
        let (buf, n) = payload(&cfg);
        assert_eq!(
            JointConfig::decode(&JointConfig::for_joint(0), &buf[..n]),
            Ok(cfg)
        );
    }

    #[test]
    fn refused_unknown_duplicate_and_foreign_records() {
        let d = JointConfig::for_joint(1);
        let (buf, n) = payload(&d);
        let mut p = buf;
        p[0] = 4;
        assert_eq!(
            JointConfig::decode(&d, &p[..n]),
            Err(CorruptReason::WrongJoint {
                stored: 4,
                expected: 1
            })
        );
        let mut p = buf;
        p[2] = 0xEE;
        assert_eq!(
            JointConfig::decode(&d, &p[..n]),
            Err(CorruptReason::UnknownItem(0xEE))
        );
        let mut p = buf;
        p[5] = p[2];
        assert_eq!(
            JointConfig::decode(&d, &p[..n]),
            Err(CorruptReason::DuplicateItem(p[2]))
        );
        assert_eq!(
            JointConfig::decode(&d, &buf[..n - 1]),
            Err(CorruptReason::Malformed)
        );
        assert_eq!(JointConfig::decode(&d, &[]), Err(CorruptReason::Malformed));
        // A value this firmware refuses (address 0x80).
        let mut p = buf;
        let k = ConfigItem::ALL
            .iter()
            .position(|i| *i == ConfigItem::Address)
            .unwrap();
        p[3 + 3 * k] = 0x80;
        assert!(matches!(
            JointConfig::decode(&d, &p[..n]),
            Err(CorruptReason::JointRefused {
                item: ConfigItem::Address,
                value: 0x80,
                ..
            })
        ));
    }

    #[test]
    fn an_older_record_without_an_item_keeps_that_items_default() {
        let d = JointConfig::for_joint(3);
        let mut cfg = d;
        cfg.set(ConfigItem::WatchdogMs, 900).unwrap();
        cfg.set(ConfigItem::HoldTimeMs, 55).unwrap();
        // Record with only the WatchdogMs item.
        let v = 900u16.to_le_bytes();
        let rec = [3, 1, ConfigItem::WatchdogMs.code(), v[0], v[1]];
        let got = JointConfig::decode(&d, &rec).unwrap();
        assert_eq!(got.watchdog_ms, 900);
        assert_eq!(got.limits.hold_time_ms, d.limits.hold_time_ms);
    }
}
