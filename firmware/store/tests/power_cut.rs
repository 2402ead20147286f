//! THE store test: a power cut at every point of a save (every word
//! program and every page erase, cut cleanly or leaving a half-programmed
//! word / half-erased page), over a sequence of saves long enough that the
//! store fills and garbage-collects several times. After each cut the
//! joint "reboots" and loads: it must get exactly the old or the new
//! configuration, never defaults when a good copy existed, never anything
//! else; a second cut during that boot-time load (which may repair) must
//! not change this either; and the store must keep working.

use navi_joint::config::ConfigItem;
use navi_joint::JointConfig;
use navi_master::MasterConfig;
use navi_store::ram::{Cut, RamFlash};
use navi_store::{
    load_joint, load_master, save_joint, save_master, CorruptReason, DefaultsReason, LoadOutcome,
    SaveOutcome,
};

/// 4 pages of 256 bytes: 3 joint records per page, so a page fills every
/// 3 saves and garbage collection (copy live items, erase) runs often.
type Small = RamFlash<1024, 256>;
/// The board's geometry: STM32F411 sectors 1-3, 16 KiB each.
type Board = RamFlash<{ 48 * 1024 }, { 16 * 1024 }>;

const CUTS: [Cut; 2] = [Cut::Clean, Cut::Torn];

/// A distinct valid configuration of joint `index` for each `k`.
fn joint_config(index: u8, k: u16) -> JointConfig {
    let mut c = JointConfig::for_joint(index);
    c.set(ConfigItem::WatchdogMs, 200 + k).unwrap();
    c.set(ConfigItem::ZeroOffsetCounts, k.wrapping_mul(2_731)).unwrap();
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
            assert!(cfg == *old || cfg == *new, "{ctx}: loaded neither old nor new");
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
            assert!(save_joint(&mut f, new).is_err(), "{ctx}: save survived the cut");
            f.power_on();

            // First boot after the cut (it may repair: count its writes).
            let mut probe = f.clone();
            let first = load_checked(&mut probe, old, new, &ctx);
            // Once a boot has seen a copy, every later boot sees the same.
            let again = load_checked(&mut probe, old, new, &ctx);
            assert_eq!(first, again, "{ctx}: second boot loaded another copy");
            let repair_ops = {
                let mut p = f.clone();
                p.reset_ops();
                load_joint(&mut p, 0).unwrap();
                p.ops()
            };
            // A second power cut during that boot's repair.
            for m in 0..repair_ops {
                for how2 in CUTS {
                    let ctx2 = format!("{ctx}, then cut {how2:?} at load op {m}");
                    let mut g = f.clone();
                    g.cut_after(m, how2);
                    let _ = load_joint(&mut g, 0);
                    g.power_on();
                    load_checked(&mut g, old, new, &ctx2);
                }
            }

            // The store keeps working: the save retried succeeds without
            // having to erase everything, and loads back.
            let outcome = save_joint(&mut probe, new).unwrap_or_else(|e| panic!("{ctx}: {e:?}"));
            assert_ne!(outcome, SaveOutcome::WrittenAfterErase, "{ctx}");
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
        assert_eq!(save_joint(&mut done, &new), Ok(SaveOutcome::Written), "save {k}");
        let ops = done.ops();
        let erases = done.stats().pages_erased - flash.stats().pages_erased;
        if exhaustive(k, erases) {
            tried += cut_everywhere(&flash, old.as_ref(), &new, ops, &format!("save {k}"));
            gc_saves_cut += u32::from(erases > 0);
        }
        assert_eq!(load_joint(&mut done, 0).unwrap(), (new, LoadOutcome::Loaded));
        flash = done;
        old = Some(new);
    }
    assert_eq!(flash.stats().words_rewritten, 0, "a word was programmed twice");
    (tried, gc_saves_cut)
}

#[test]
fn power_cut_at_every_point_of_every_save_never_loses_or_corrupts() {
    // 40 saves over 4 small pages: the store wraps around ~3 times.
    let (tried, gc) = run_sequence::<1024, 256>(40, |_, _| true);
    assert!(gc >= 10, "only {gc} garbage-collecting saves were cut");
    eprintln!("small geometry: {tried} cut points, {gc} garbage-collecting saves cut");
}

#[test]
fn power_cut_with_the_board_geometry_through_garbage_collection() {
    // 16 KiB pages hold ~200 records: 450 saves pass two page switches.
    // Every save that erases (and every 50th) is cut everywhere.
    let (tried, gc) = run_sequence::<{ 48 * 1024 }, { 16 * 1024 }>(450, |k, erases| {
        erases > 0 || k % 50 == 0
    });
    assert!(gc >= 2, "only {gc} garbage-collecting saves were cut");
    eprintln!("board geometry: {tried} cut points, {gc} garbage-collecting saves cut");
}

/// Two record kinds in one store: garbage collection must carry the record
/// that is not being saved across every erase, whatever the cut.
#[test]
fn power_cut_never_disturbs_the_other_record() {
    let mut flash = Small::new();
    let mut master = master_config(0);
    save_master(&mut flash, &master).unwrap();
    let mut old_joint: Option<JointConfig> = None;
    for k in 0..24u16 {
        let before = flash.clone();
        if k % 3 == 2 {
            // A master save; the joint record must stay exactly as is.
            let new_master = master_config(k);
            let mut done = before.clone();
            done.reset_ops();
            save_master(&mut done, &new_master).unwrap();
            for n in 0..done.ops() {
                for how in CUTS {
                    let mut f = before.clone();
                    f.cut_after(n, how);
                    assert!(save_master(&mut f, &new_master).is_err());
                    f.power_on();
                    let (m, out) = load_master(&mut f, MasterConfig::default_arm(42)).unwrap();
                    assert_eq!(out, LoadOutcome::Loaded, "master {k} cut {how:?}@{n}");
                    assert!(m == master || m == new_master, "master {k} cut {how:?}@{n}");
                    let j = old_joint.unwrap();
                    assert_eq!(load_joint(&mut f, 0).unwrap(), (j, LoadOutcome::Loaded));
                }
            }
            master = new_master;
            flash = done;
        } else {
            let new = joint_config(0, k);
            let mut done = before.clone();
            done.reset_ops();
            save_joint(&mut done, &new).unwrap();
            for n in 0..done.ops() {
                for how in CUTS {
                    let ctx = format!("joint {k} cut {how:?}@{n}");
                    let mut f = before.clone();
                    f.cut_after(n, how);
                    assert!(save_joint(&mut f, &new).is_err());
                    f.power_on();
                    load_checked(&mut f, old_joint.as_ref(), &new, &ctx);
                    let (m, out) = load_master(&mut f, MasterConfig::default_arm(42)).unwrap();
                    assert_eq!((m, out), (master.clone(), LoadOutcome::Loaded), "{ctx}");
                }
            }
            old_joint = Some(new);
            flash = done;
        }
    }
    assert!(flash.stats().pages_erased >= 4, "no garbage collection ran");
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
    assert_eq!(save_joint(&mut f, &c), Ok(SaveOutcome::Written));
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
        Err(navi_store::StoreError::Refused(CorruptReason::JointInvalid(_)))
    ));
    assert!(f.bytes().iter().all(|&b| b == 0xFF));
}

/// Where the one stored record's payload sits in the flash.
fn find(hay: &[u8], needle: &[u8]) -> usize {
    hay.windows(needle.len())
        .position(|w| w == needle)
        .expect("record not found in flash")
}

#[test]
fn a_corrupted_byte_in_the_only_copy_gives_defaults_and_a_fault() {
    let c = joint_config(1, 9);
    let mut clean = Board::new();
    save_joint(&mut clean, &c).unwrap();
    // The record starts with version 1, length, then joint index 1 and
    // the item count: locate it, then damage each of its bytes in turn.
    let n_items = ConfigItem::ALL.len() as u8;
    let at = find(clean.bytes(), &[1, 2 + 3 * n_items, 0, 1, n_items]);
    let len = 7 + 2 + 3 * usize::from(n_items);
    for i in at..at + len {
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
        // Saving again repairs it.
        assert_eq!(save_joint(&mut f, &c), Ok(SaveOutcome::Written), "byte {i}");
        assert_eq!(load_joint(&mut f, 1).unwrap(), (c, LoadOutcome::Loaded));
    }
}

#[test]
fn a_damaged_item_header_gives_defaults_and_a_fault_then_save_recovers() {
    let c = joint_config(1, 3);
    let mut clean = Board::new();
    save_joint(&mut clean, &c).unwrap();
    let n_items = ConfigItem::ALL.len() as u8;
    // The item header (data CRC, length, length CRC) sits in the 8 bytes
    // before the key byte that precedes the record.
    let at = find(clean.bytes(), &[1, 2 + 3 * n_items, 0, 1, n_items]) - 1 - 8;
    for i in at..at + 8 {
        let mut f = clean.clone();
        f.bytes_mut()[i] ^= 0x01;
        let (cfg, out) = load_joint(&mut f, 1).unwrap();
        assert_eq!(cfg, JointConfig::for_joint(1), "byte {i}");
        assert!(out.is_fault(), "byte {i}: {out:?}");
        let saved = save_joint(&mut f, &c).unwrap();
        assert_ne!(saved, SaveOutcome::Unchanged, "byte {i}");
        assert_eq!(load_joint(&mut f, 1).unwrap(), (c, LoadOutcome::Loaded), "byte {i}");
    }
}

#[test]
fn a_damaged_newest_copy_falls_back_to_the_previous_one() {
    let (a, b) = (joint_config(0, 1), joint_config(0, 2));
    let mut f = Board::new();
    save_joint(&mut f, &a).unwrap();
    save_joint(&mut f, &b).unwrap();
    // Damage the newest copy's watchdog value (b: 202 ms; a: 201 ms).
    let n_items = ConfigItem::ALL.len() as u8;
    let head = [1, 2 + 3 * n_items, 0, 0, n_items];
    let first = find(f.bytes(), &head);
    let second = first + 1 + find(&f.bytes()[first + 1..], &head);
    f.bytes_mut()[second + 8] ^= 0x40;
    // Indistinguishable from a save cut by power loss: the previous copy.
    assert_eq!(load_joint(&mut f, 0).unwrap(), (a, LoadOutcome::Loaded));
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
    assert_eq!(
        load_joint(&mut f, 0),
        Err(navi_store::StoreError::Geometry)
    );
}

#[test]
fn debug_save9() {
    let mut flash = Small::new();
    for k in 0..9u16 {
        save_joint(&mut flash, &joint_config(0, k)).unwrap();
    }
    let new = joint_config(0, 9);
    for n in 0..4 {
        let mut f = flash.clone();
        let e0 = f.stats().pages_erased;
        f.cut_after(n, Cut::TornTail);
        let r = save_joint(&mut f, &new);
        eprintln!("cut at {n}: {r:?} erases {}", f.stats().pages_erased - e0);
        f.power_on();
        let (cfg, out) = load_joint(&mut f, 0).unwrap();
        let which = (0..10).find(|&k| joint_config(0, k) == cfg);
        eprintln!("  loaded {out:?} = config {which:?} (watchdog {})", cfg.watchdog_ms);
    }
}
