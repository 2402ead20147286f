//! Property tests: random valid configurations round-trip exactly; random
//! save histories with random power cuts never load anything but the last
//! confirmed or the interrupted copy; random bit rot never loads a
//! configuration that was not saved; arbitrary payload bytes never panic
//! the decoders and never decode into an invalid configuration.

use navi_joint::config::ConfigItem;
use navi_joint::JointConfig;
use navi_master::MasterConfig;
use navi_store::ram::{Cut, RamFlash};
use navi_store::record::{Persist, MAX_PAYLOAD_LEN};
use navi_store::{load_joint, save_joint, LoadOutcome};
use proptest::prelude::*;

type Small = RamFlash<1024, 256>;
type Medium = RamFlash<{ 3 * 1024 }, 1024>;

/// A valid configuration of joint `index`: random CONFIGURE items applied
/// with `set` (refused ones are skipped, as the joint itself does).
fn config_from(index: u8, edits: &[(usize, u16)]) -> JointConfig {
    let mut c = JointConfig::for_joint(index);
    for &(i, v) in edits {
        let _ = c.set(ConfigItem::ALL[i % ConfigItem::ALL.len()], v);
    }
    c
}

fn edits() -> impl Strategy<Value = Vec<(usize, u16)>> {
    // Values near the useful ranges as well as anywhere in u16.
    let value = prop_oneof![0u16..4000, any::<u16>(), 0u16..2];
    prop::collection::vec((0usize..64, value), 0..24)
}

fn cut() -> impl Strategy<Value = Cut> {
    prop_oneof![
        Just(Cut::Clean),
        Just(Cut::Torn),
        Just(Cut::TornTail),
        any::<u32>().prop_map(Cut::Random),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn random_configurations_round_trip(index in 0u8..6, e in edits(), again in edits()) {
        let c = config_from(index, &e);
        let mut f = Medium::new();
        save_joint(&mut f, &c).unwrap();
        prop_assert_eq!(load_joint(&mut f, index).unwrap(), (c, LoadOutcome::Loaded));
        // A second configuration supersedes the first.
        let d = config_from(index, &again);
        save_joint(&mut f, &d).unwrap();
        prop_assert_eq!(load_joint(&mut f, index).unwrap(), (d, LoadOutcome::Loaded));
        // Payload level too.
        let mut p = [0u8; MAX_PAYLOAD_LEN];
        let n = d.encode(&mut p).unwrap();
        prop_assert_eq!(JointConfig::decode(&JointConfig::for_joint(index), &p[..n]), Ok(d));
    }

    #[test]
    fn random_histories_with_random_power_cuts(
        steps in prop::collection::vec((edits(), any::<bool>(), 0u32..40, cut()), 1..30)
    ) {
        let mut f = Small::new();
        let mut confirmed: Option<JointConfig> = None;
        for (e, do_cut, at, how) in steps {
            let new = config_from(0, &e);
            if do_cut {
                f.cut_after(at, how);
            }
            let saved = save_joint(&mut f, &new).is_ok();
            f.power_on();
            let (got, out) = load_joint(&mut f, 0).unwrap();
            if saved {
                prop_assert_eq!((got, out), (new, LoadOutcome::Loaded));
            } else if let Some(old) = confirmed {
                prop_assert_eq!(out, LoadOutcome::Loaded);
                prop_assert!(got == old || got == new, "neither old nor new");
            } else {
                prop_assert!(got == new || got == JointConfig::for_joint(0));
            }
            // What loads now is what the joint runs with: the new baseline.
            if out == LoadOutcome::Loaded {
                confirmed = Some(got);
            }
        }
    }

    #[test]
    fn bit_rot_never_loads_a_configuration_that_was_not_saved(
        history in prop::collection::vec(edits(), 1..8),
        flips in prop::collection::vec((0usize..1024, 0u8..8), 1..4),
    ) {
        let mut f = Small::new();
        let saved: Vec<JointConfig> = history.iter().map(|e| config_from(0, e)).collect();
        for c in &saved {
            save_joint(&mut f, c).unwrap();
        }
        for (at, bit) in flips {
            f.bytes_mut()[at] ^= 1 << bit;
        }
        let (got, out) = load_joint(&mut f, 0).unwrap();
        match out {
            LoadOutcome::Loaded => prop_assert!(saved.contains(&got), "loaded an unsaved config"),
            LoadOutcome::Defaults(_) => prop_assert_eq!(got, JointConfig::for_joint(0)),
        }
        // The store recovers with the next save.
        let c = config_from(0, &history[0]);
        save_joint(&mut f, &c).unwrap();
        prop_assert_eq!(load_joint(&mut f, 0).unwrap(), (c, LoadOutcome::Loaded));
    }

    #[test]
    fn decoders_are_total_and_only_yield_valid_configurations(
        bytes in prop::collection::vec(any::<u8>(), 0..MAX_PAYLOAD_LEN),
        index in 0u8..6,
    ) {
        if let Ok(c) = JointConfig::decode(&JointConfig::for_joint(index), &bytes) {
            prop_assert_eq!(c.validate(), Ok(()));
            prop_assert_eq!(c.joint_index, index);
        }
        if let Ok(m) = MasterConfig::decode(&MasterConfig::default_arm(1), &bytes) {
            prop_assert_eq!(m.validate(), Ok(()));
        }
    }

    /// Well-formed joint payloads with random items and values: whatever
    /// decodes is valid, and a payload made from a valid configuration
    /// always decodes (the retry order never refuses a valid set).
    #[test]
    fn structured_joint_payloads(
        pairs in prop::collection::vec((0usize..64, any::<u16>()), 0..20),
        e in edits(),
    ) {
        let d = JointConfig::for_joint(2);
        let mut p = vec![2u8, pairs.len() as u8];
        for (i, v) in &pairs {
            p.push(ConfigItem::ALL[i % ConfigItem::ALL.len()].code());
            p.extend_from_slice(&v.to_le_bytes());
        }
        if let Ok(c) = JointConfig::decode(&d, &p) {
            prop_assert_eq!(c.validate(), Ok(()));
        }
        let c = config_from(2, &e);
        let mut buf = [0u8; MAX_PAYLOAD_LEN];
        let n = c.encode(&mut buf).unwrap();
        prop_assert_eq!(JointConfig::decode(&d, &buf[..n]), Ok(c));
    }
}
