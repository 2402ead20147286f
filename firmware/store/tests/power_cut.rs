//! THE store test: a power cut at every point of a save (every word
//! program and every page erase, cut cleanly, leaving a half-programmed
//! word / half-erased page, or leaving "undefined" bytes), over a sequence of saves long enough that the
//! store fills and garbage-collects several times. After each cut the
//! joint "reboots" and loads: it must get exactly the old or the new
//! configuration, never defaults when a good copy existed, never anything
//! else; loading writes nothing (so a cut during boot cannot matter);
//! and the store keeps working.

use navi_joint::config::ConfigItem;
use navi_joint::JointConfig;
use navi_master::MasterConfig;
use navi_store::ram::{Cut, RamFlash};
use navi_store::{
    erase_all, load_joint, load_master, save_joint, save_master, CorruptReason, DefaultsReason,
    LoadOutcome, SaveOutcome, StoreError,
};

/// 4 pages of 256 bytes = 2 slots each: a page fills every 2 saves, so the
/// ring wraps and erases often.
type Small = RamFlash<1024, 256>;
/// The board's geometry: STM32F411 sectors 1-3, 16 KiB each.
type Board = RamFlash<{ 48 * 1024 }, { 16 * 1024 }>;

const CUTS: [Cut; 5] = [
    Cut::Clean,
    Cut::Torn,
    Cut::TornTail,
    Cut::Random(1),
    Cut::Random(0xDEAD_BEEF),
];

/// A distinct valid configuration of joint `index` for each `k`.
fn joint_config(index: u8, k: u16) -> JointConfig {
    let mut c = JointConfig::for_joint(index);
    c.set(ConfigItem::WatchdogMs, 200 + k).unwrap();
    c.set(ConfigItem::ZeroOffsetCounts, k.wrapping_mul(2_731))
        .unwrap();
    c.set(ConfigItem::HoldTimeMs, 10 + k % 50).unwrap();
    c.set(ConfigItem::Direction, k % 2).unwrap();
    c.set(ConfigItem::ClutchThresholdMa, 400 + (k % 7) * 50)
        .unwrap();
    c
}

fn master_config(k: u16) -> MasterConfig {
    let mut m = MasterConfig::default_arm(42);
    m.watchdog_ms = 100 + u32::from(k);
    m.retries = (k % 5) as u8;
    m
}

/// Loads joint 0 and checks the outcome against the old and new copies.
fn load_checked<const S: usize, const P: usize>(
    f: &mut RamFlash<S, P>,
    old: Option<&JointConfig>,
    new: &JointConfig,
    ctx: &str,
) -> JointConfig {
    let (cfg, outcome) = load_joint(f, 0).unwrap_or_else(|e| panic!("{ctx}: load error {e:?}"));
    match old {
        Some(old) => {
            assert_eq!(outcome, LoadOutcome::Loaded, "{ctx}: good copy lost");
            assert!(
                cfg == *old || cfg == *new,
                "{ctx}: loaded neither old nor new"
            );
        }
        None => match outcome {
            LoadOutcome::Loaded => assert_eq!(cfg, *new, "{ctx}: first save loaded wrong"),
            // The first save ever was cut: defaults (a fault if part of it
            // reached the flash).
            LoadOutcome::Defaults(
                DefaultsReason::NoRecord
                | DefaultsReason::Corrupt {
                    reason: CorruptReason::NoValidCopy,
                },
            ) => assert_eq!(cfg, JointConfig::for_joint(0), "{ctx}"),
            other => panic!("{ctx}: unexpected {other:?}"),
        },
    }
    cfg
}

/// Cuts the save of `new` over `before` at every operation, in every cut
/// mode, and checks load, a second cut during load, and a later save.
/// Returns the number of cut points tried.
fn cut_everywhere<const S: usize, const P: usize>(
    before: &RamFlash<S, P>,
    old: Option<&JointConfig>,
    new: &JointConfig,
    save_ops: u32,
    ctx: &str,
) -> u32 {
    let mut tried = 0;
    for n in 0..save_ops {
        for how in CUTS {
            let ctx = format!("{ctx}, cut {how:?} at op {n}/{save_ops}");
            let mut f = before.clone();
            f.cut_after(n, how);
            assert!(
                save_joint(&mut f, new).is_err(),
                "{ctx}: save survived the cut"
            );
            f.power_on();

            // First boot after the cut; it must not write.
            let mut probe = f.clone();
            probe.reset_ops();
            let first = load_checked(&mut probe, old, new, &ctx);
            assert_eq!(probe.ops(), 0, "{ctx}: load wrote to flash");
            // Once a boot has seen a copy, every later boot sees the same.
            let again = load_checked(&mut probe, old, new, &ctx);
            assert_eq!(first, again, "{ctx}: second boot loaded another copy");

            // The store keeps working: the save retried succeeds and loads
            // back.
            save_joint(&mut probe, new).unwrap_or_else(|e| panic!("{ctx}: {e:?}"));
            assert_eq!(
                load_joint(&mut probe, 0).unwrap(),
                (*new, LoadOutcome::Loaded),
                "{ctx}: retried save"
            );
            tried += 1;
        }
    }
    tried
}

/// Runs `saves` saves in sequence, cutting each one everywhere when
/// `exhaustive(k, erases)` says so; returns (cut points, erasing saves cut).
fn run_sequence<const S: usize, const P: usize>(
    saves: u16,
    exhaustive: impl Fn(u16, u32) -> bool,
) -> (u32, u32) {
    let mut flash = RamFlash::<S, P>::new();
    let mut old: Option<JointConfig> = None;
    let (mut tried, mut gc_saves_cut) = (0, 0);
    for k in 0..saves {
        let new = joint_config(0, k);
        let mut done = flash.clone();
        done.reset_ops();
        assert!(
            matches!(save_joint(&mut done, &new), Ok(SaveOutcome::Written { .. })),
            "save {k}"
        );
        let ops = done.ops();
        let erases = done.stats().pages_erased - flash.stats().pages_erased;
        if exhaustive(k, erases) {
            tried += cut_everywhere(&flash, old.as_ref(), &new, ops, &format!("save {k}"));
            gc_saves_cut += u32::from(erases > 0);
        }
        assert_eq!(
            load_joint(&mut done, 0).unwrap(),
            (new, LoadOutcome::Loaded)
        );
        flash = done;
        old = Some(new);
    }
    assert_eq!(
        flash.stats().words_rewritten,
        0,
        "a word was programmed twice"
    );
    (tried, gc_saves_cut)
}

#[test]
fn power_cut_at_every_point_of_every_save_never_loses_or_corrupts() {
    // 40 saves over 4 pages of 2 slots: the ring wraps 5 times.
    let (tried, gc) = run_sequence::<1024, 256>(40, |_, _| true);
    assert!(gc >= 15, "only {gc} erasing saves were cut");
    eprintln!("small geometry: {tried} cut points, {gc} erasing saves cut");
}

#[test]
fn power_cut_with_the_board_geometry_through_garbage_collection() {
    // 16 KiB pages hold 128 records: the first erase is save 384 (the
    // ring is back at page 0), then one every 128 saves. Every save that
    // erases or switches pages (and every 50th) is cut everywhere.
    let (tried, gc) = run_sequence::<{ 48 * 1024 }, { 16 * 1024 }>(800, |k, erases| {
        erases > 0 || k % 128 == 0 || k % 50 == 0
    });
    assert!(gc >= 4, "only {gc} erasing saves were cut");
    eprintln!("board geometry: {tried} cut points, {gc} erasing saves cut");
}

/// One window holds one record kind: a joint never loads a master's record
/// (a board flashed with the other image before); its first save takes the
/// window over, with no erase command needed.
#[test]
fn a_record_of_another_kind_is_not_loaded_and_the_next_save_supersedes_it() {
    let mut f = Small::new();
    save_master(&mut f, &master_config(3)).unwrap();
    let (cfg, out) = load_joint(&mut f, 0).unwrap();
    assert_eq!(cfg, JointConfig::for_joint(0));
    assert_eq!(
        out,
        LoadOutcome::Defaults(DefaultsReason::Corrupt {
            reason: CorruptReason::OtherKind { key: 0x02 }
        })
    );
    let j = joint_config(0, 1);
    assert_eq!(
        save_joint(&mut f, &j),
        Ok(SaveOutcome::Written { erased: false })
    );
    assert_eq!(load_joint(&mut f, 0).unwrap(), (j, LoadOutcome::Loaded));
    // And back: the master firmware sees the joint's record as foreign.
    let (m, out) = load_master(&mut f, MasterConfig::default_arm(42)).unwrap();
    assert_eq!(m, MasterConfig::default_arm(42));
    assert!(out.is_fault());
    erase_all(&mut f).unwrap();
    assert_eq!(
        load_joint(&mut f, 0).unwrap(),
        (cfg, LoadOutcome::Defaults(DefaultsReason::NoRecord))
    );
}

#[test]
fn the_master_record_survives_a_cut_at_every_point_too() {
    let mut flash = Small::new();
    let mut old: Option<MasterConfig> = None;
    for k in 0..20u16 {
        let new = master_config(k);
        let mut done = flash.clone();
        done.reset_ops();
        save_master(&mut done, &new).unwrap();
        for n in 0..done.ops() {
            for how in CUTS {
                let mut f = flash.clone();
                f.cut_after(n, how);
                assert!(save_master(&mut f, &new).is_err());
                f.power_on();
                let (m, out) = load_master(&mut f, MasterConfig::default_arm(42)).unwrap();
                match &old {
                    Some(o) => {
                        assert_eq!(out, LoadOutcome::Loaded, "master {k} cut {how:?}@{n}");
                        assert!(m == *o || m == new, "master {k} cut {how:?}@{n}");
                    }
                    None => assert!(m == new || m == MasterConfig::default_arm(42)),
                }
            }
        }
        old = Some(new);
        flash = done;
    }
    assert!(flash.stats().pages_erased >= 4, "the ring never wrapped");
}

#[test]
fn a_blank_store_loads_defaults_without_a_fault() {
    let mut f = Board::new();
    let (cfg, out) = load_joint(&mut f, 4).unwrap();
    assert_eq!(cfg, JointConfig::for_joint(4));
    assert_eq!(out, LoadOutcome::Defaults(DefaultsReason::NoRecord));
    assert!(!out.is_fault());
}

#[test]
fn saving_an_identical_configuration_writes_nothing() {
    let mut f = Board::new();
    let c = joint_config(2, 5);
    assert_eq!(
        save_joint(&mut f, &c),
        Ok(SaveOutcome::Written { erased: false })
    );
    let written = f.stats().words_written;
    assert_eq!(save_joint(&mut f, &c), Ok(SaveOutcome::Unchanged));
    assert_eq!(f.stats().words_written, written);
    assert_eq!(load_joint(&mut f, 2).unwrap(), (c, LoadOutcome::Loaded));
}

#[test]
fn an_invalid_configuration_is_not_saved() {
    let mut f = Board::new();
    let mut c = JointConfig::for_joint(0);
    c.limits.min_angle_counts = c.limits.max_angle_counts;
    assert!(matches!(
        save_joint(&mut f, &c),
        Err(StoreError::Refused(CorruptReason::JointInvalid(_)))
    ));
    assert!(f.bytes().iter().all(|&b| b == 0xFF));
}

#[test]
fn a_corrupted_byte_in_the_only_copy_gives_defaults_and_a_fault() {
    let c = joint_config(1, 9);
    let mut clean = Board::new();
    save_joint(&mut clean, &c).unwrap();
    // The only copy is slot 0 of page 0: damage each of its bytes in turn.
    let len = 12 + 2 + 3 * ConfigItem::ALL.len();
    assert!(clean.bytes()[len..].iter().all(|&b| b == 0xFF));
    for i in 0..len {
        let mut f = clean.clone();
        f.bytes_mut()[i] ^= 0x10;
        let (cfg, out) = load_joint(&mut f, 1).unwrap();
        assert_eq!(cfg, JointConfig::for_joint(1), "byte {i}");
        assert_eq!(
            out,
            LoadOutcome::Defaults(DefaultsReason::Corrupt {
                reason: CorruptReason::NoValidCopy
            }),
            "byte {i}"
        );
        assert!(out.is_fault());
        // Saving again repairs it (no valid copy: page 0 is erased first).
        assert_eq!(
            save_joint(&mut f, &c),
            Ok(SaveOutcome::Written { erased: true }),
            "byte {i}"
        );
        assert_eq!(load_joint(&mut f, 1).unwrap(), (c, LoadOutcome::Loaded));
    }
}

#[test]
fn a_damaged_newest_copy_falls_back_to_the_previous_one() {
    let (a, b) = (joint_config(0, 1), joint_config(0, 2));
    let mut f = Board::new();
    save_joint(&mut f, &a).unwrap();
    save_joint(&mut f, &b).unwrap();
    // Damage the newest copy (slot 1): indistinguishable from a save cut
    // by power loss, so the previous copy loads.
    f.bytes_mut()[128 + 20] ^= 0x40;
    assert_eq!(load_joint(&mut f, 0).unwrap(), (a, LoadOutcome::Loaded));
}

#[test]
fn a_newer_format_version_gives_defaults_and_a_fault() {
    let mut f = Board::new();
    save_joint(&mut f, &joint_config(0, 1)).unwrap();
    // Rewrite slot 0 as version 2 with a matching CRC (newer firmware).
    let len = 2 + 3 * ConfigItem::ALL.len();
    let b = f.bytes_mut();
    b[5] = 2;
    let crc = navi_store::record::RECORD_CRC.checksum(&b[..8 + len]);
    b[8 + len..12 + len].copy_from_slice(&crc.to_le_bytes());
    let (_, out) = load_joint(&mut f, 0).unwrap();
    assert_eq!(
        out,
        LoadOutcome::Defaults(DefaultsReason::Corrupt {
            reason: CorruptReason::Version {
                found: 2,
                supported: 1
            }
        })
    );
}

#[test]
fn a_record_from_another_joint_is_refused() {
    let mut f = Board::new();
    save_joint(&mut f, &joint_config(3, 1)).unwrap();
    let (cfg, out) = load_joint(&mut f, 2).unwrap();
    assert_eq!(cfg, JointConfig::for_joint(2));
    assert_eq!(
        out,
        LoadOutcome::Defaults(DefaultsReason::Corrupt {
            reason: CorruptReason::WrongJoint {
                stored: 3,
                expected: 2
            }
        })
    );
}

#[test]
fn a_window_of_one_page_is_refused() {
    let mut f = RamFlash::<256, 256>::new();
    assert_eq!(load_joint(&mut f, 0), Err(StoreError::Geometry));
}
