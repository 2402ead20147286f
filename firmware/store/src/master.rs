//! The master's record: the joint addresses and the bus and link timing
//! of `navi_master::MasterConfig`. The firmware build id is not stored (it
//! belongs to the running image, so it comes from the defaults).
//!
//! Payload (version 1), integers little-endian:
//! `[count, addr x count, cycle_hz u32, retries u8, watchdog_ms u32,
//! bus_hz u32]`.

use embedded_storage::nor_flash::NorFlash;
use heapless::Vec;
use navi_master::MasterConfig;
use navi_protocol::MAX_JOINTS;

use crate::record::Persist;
use crate::{load, save, CorruptReason, LoadOutcome, SaveOutcome, StoreError};

/// Bytes after the address list.
const TAIL_LEN: usize = 4 + 1 + 4 + 4;

impl Persist for MasterConfig {
    const KEY: u8 = 0x02;
    const VERSION: u8 = 1;

    fn validate(&self) -> Result<(), CorruptReason> {
        MasterConfig::validate(self).map_err(CorruptReason::MasterInvalid)
    }

    fn encode(&self, out: &mut [u8]) -> Option<usize> {
        let count = self.joint_addrs.len();
        let n = 1 + count + TAIL_LEN;
        let out = out.get_mut(..n)?;
        out[0] = count as u8;
        out[1..1 + count].copy_from_slice(&self.joint_addrs);
        let tail = &mut out[1 + count..];
        tail[0..4].copy_from_slice(&self.cycle_hz.to_le_bytes());
        tail[4] = self.retries;
        tail[5..9].copy_from_slice(&self.watchdog_ms.to_le_bytes());
        tail[9..13].copy_from_slice(&self.bus_hz.to_le_bytes());
        Some(n)
    }

    fn decode(defaults: &Self, payload: &[u8]) -> Result<Self, CorruptReason> {
        let [count, rest @ ..] = payload else {
            return Err(CorruptReason::Malformed);
        };
        let count = usize::from(*count);
        if count > MAX_JOINTS || rest.len() != count + TAIL_LEN {
            return Err(CorruptReason::Malformed);
        }
        let (addrs, tail) = rest.split_at(count);
        let u32_at =
            |i: usize| u32::from_le_bytes([tail[i], tail[i + 1], tail[i + 2], tail[i + 3]]);
        let cfg = MasterConfig {
            joint_addrs: Vec::from_slice(addrs).map_err(|_| CorruptReason::Malformed)?,
            cycle_hz: u32_at(0),
            retries: tail[4],
            watchdog_ms: u32_at(5),
            bus_hz: u32_at(9),
            firmware_build_id: defaults.firmware_build_id,
        };
        cfg.validate().map_err(CorruptReason::MasterInvalid)?;
        Ok(cfg)
    }
}

/// Loads the master configuration: the stored one, or `defaults` (e.g.
/// `MasterConfig::default_arm(build_id)`) with the reason.
pub fn load_master<F: NorFlash>(
    flash: &mut F,
    defaults: MasterConfig,
) -> Result<(MasterConfig, LoadOutcome), StoreError<F::Error>> {
    load(flash, defaults)
}

/// Saves the master configuration (refused if `validate()` fails). The
/// master stalls during the write too: no bus cycle runs meanwhile, so
/// every joint's watchdog must outlast it (stop the arm first).
pub fn save_master<F: NorFlash>(
    flash: &mut F,
    cfg: &MasterConfig,
) -> Result<SaveOutcome, StoreError<F::Error>> {
    save(flash, cfg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::record::MAX_PAYLOAD_LEN;

    #[test]
    fn round_trip_keeps_the_build_id_of_the_running_firmware() {
        let mut cfg = MasterConfig::default_arm(7);
        cfg.joint_addrs.truncate(3);
        cfg.joint_addrs[2] = 0x40;
        cfg.bus_hz = 100_000;
        cfg.cycle_hz = 200;
        cfg.watchdog_ms = 350;
        cfg.retries = 1;
        let mut buf = [0u8; MAX_PAYLOAD_LEN];
        let n = cfg.encode(&mut buf).unwrap();
        assert_eq!(n, 1 + 3 + TAIL_LEN);
        let back = MasterConfig::decode(&MasterConfig::default_arm(9), &buf[..n]).unwrap();
        assert_eq!(back.firmware_build_id, 9);
        assert_eq!(
            MasterConfig {
                firmware_build_id: 7,
                ..back
            },
            cfg
        );
    }

    #[test]
    fn refuses_bad_layout_and_invalid_values() {
        let d = MasterConfig::default_arm(1);
        let mut buf = [0u8; MAX_PAYLOAD_LEN];
        let n = d.encode(&mut buf).unwrap();
        assert_eq!(
            MasterConfig::decode(&d, &buf[..n - 1]),
            Err(CorruptReason::Malformed)
        );
        let mut bad = buf;
        bad[0] = 7;
        assert_eq!(
            MasterConfig::decode(&d, &bad[..n]),
            Err(CorruptReason::Malformed)
        );
        let mut dup = buf;
        dup[2] = dup[1];
        assert!(matches!(
            MasterConfig::decode(&d, &dup[..n]),
            Err(CorruptReason::MasterInvalid(
                navi_master::ConfigError::DuplicateAddress { .. }
            ))
        ));
        assert_eq!(MasterConfig::decode(&d, &[]), Err(CorruptReason::Malformed));
    }
}
