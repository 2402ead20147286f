//! The master's own configuration: `ReadMasterConfig` reports it,
//! `SaveMasterConfig` hands it to the board's flash store only while the
//! whole arm is locked and still (the erase stalls the CPU), refusals change
//! nothing, a retransmission never writes twice, and a corrupt stored copy
//! is reported to the first host.

mod common;

use common::Rig;
use navi_master::{MasterConfig, MasterSaveError};
use navi_protocol::i2c::JointMode;
use navi_protocol::link::{
    ConfigSource, ErrorCode, HostToMaster, JointSel, MasterSettings, MasterToHost,
};

fn rig_with_store(source: ConfigSource) -> Rig {
    let mut rig = Rig::new(6);
    rig.master.set_config_source(source);
    rig.connect();
    rig
}

fn settings_with_watchdog(rig: &Rig, watchdog_ms: u32) -> MasterSettings {
    let mut s = rig.master.config().to_settings();
    s.watchdog_ms = watchdog_ms;
    s
}

fn save(rig: &mut Rig, settings: MasterSettings) -> u16 {
    rig.send(HostToMaster::SaveMasterConfig { settings })
}

#[test]
fn a_locked_arm_saves_and_the_new_configuration_waits_for_the_restart() {
    let mut rig = rig_with_store(ConfigSource::Stored);
    let seq = {
        let s = settings_with_watchdog(&rig, 350);
        save(&mut rig, s)
    };
    rig.run_for(2_000);
    // Nothing answered until the board wrote the flash.
    assert!(rig.host.replies_to(seq).is_empty());
    let cfg = rig
        .master
        .take_master_save()
        .expect("the save is handed to the board");
    assert_eq!(cfg.watchdog_ms, 350);
    assert_eq!(cfg.firmware_build_id, rig.master.config().firmware_build_id);
    // Once only.
    assert_eq!(rig.master.take_master_save(), None);
    let after_stall = rig.now_us() + 500_000;
    rig.bus.advance_to_us(after_stall);
    rig.master.master_save_done(Ok(()), after_stall);
    rig.run_for(1_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    let read = rig.send(HostToMaster::ReadMasterConfig);
    rig.run_for(1_000);
    let running = MasterConfig::default_arm(0xB1D0).to_settings();
    assert_eq!(
        rig.host.replies_to(read),
        vec![MasterToHost::MasterConfig {
            reply_to: read,
            running,
            source: ConfigSource::Stored,
            restart_pending: true,
        }]
    );
    // The running watchdog is still the old one.
    assert_eq!(rig.master.config().watchdog_ms, 200);
}

#[test]
fn saving_the_running_configuration_leaves_no_restart_pending() {
    let mut rig = rig_with_store(ConfigSource::DefaultsBlank);
    let same = rig.master.config().to_settings();
    let seq = save(&mut rig, same);
    rig.run_for(1_000);
    assert!(rig.master.take_master_save().is_some());
    let now = rig.now_us();
    rig.master.master_save_done(Ok(()), now);
    rig.run_for(1_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Ack { reply_to: seq }]
    );
    let read = rig.send(HostToMaster::ReadMasterConfig);
    rig.run_for(1_000);
    assert!(matches!(
        rig.host.replies_to(read).as_slice(),
        [MasterToHost::MasterConfig {
            restart_pending: false,
            source: ConfigSource::DefaultsBlank,
            ..
        }]
    ));
}

#[test]
fn an_active_joint_refuses_the_save_and_nothing_is_written() {
    let mut rig = rig_with_store(ConfigSource::Stored);
    let active = rig.send(HostToMaster::SetMode {
        joint: JointSel::All,
        mode: JointMode::Active,
    });
    rig.run_with_heartbeat(300_000, 50_000);
    assert_eq!(
        rig.host.replies_to(active),
        vec![MasterToHost::Ack { reply_to: active }]
    );
    let seq = {
        let s = settings_with_watchdog(&rig, 350);
        save(&mut rig, s)
    };
    rig.run_for(1_000);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::Busy,
            joint: None,
            detail: 0,
        }]
    );
    assert_eq!(rig.master.take_master_save(), None);
}

#[test]
fn a_joint_that_becomes_active_before_the_board_takes_the_save_cancels_it() {
    let mut rig = rig_with_store(ConfigSource::Stored);
    let seq = {
        let s = settings_with_watchdog(&rig, 350);
        save(&mut rig, s)
    };
    // The request is accepted; before the board gets to it, a joint is
    // released (as if by a second host on a hypothetical shared master).
    rig.bus.joint(2).brake_locked = false;
    rig.bus.joint(2).state = navi_protocol::i2c::JointState::Active;
    rig.run_for(3_000);
    assert_eq!(rig.master.take_master_save(), None);
    rig.run_for(1_000);
    assert!(matches!(
        rig.host.replies_to(seq).as_slice(),
        [MasterToHost::Error {
            code: ErrorCode::Busy,
            ..
        }]
    ));
}

#[test]
fn invalid_settings_are_refused_with_the_reason_and_change_nothing() {
    let mut rig = rig_with_store(ConfigSource::Stored);
    let mut dup = rig.master.config().to_settings();
    dup.joint_addrs[4] = dup.joint_addrs[1];
    let a = save(&mut rig, dup);
    let b = {
        let s = settings_with_watchdog(&rig, 0);
        save(&mut rig, s)
    };
    rig.run_for(1_000);
    let detail = |seq| match rig.host.replies_to(seq).as_slice() {
        [MasterToHost::Error {
            code: ErrorCode::InvalidConfig,
            detail,
            ..
        }] => *detail,
        other => panic!("expected InvalidConfig, got {other:?}"),
    };
    assert_eq!(detail(a), 3, "duplicate address");
    assert_eq!(detail(b), 5, "zero watchdog");
    assert_eq!(rig.master.take_master_save(), None);
}

#[test]
fn a_master_without_a_store_says_unsupported() {
    let mut rig = Rig::new(6);
    rig.connect();
    let seq = save(&mut rig, MasterConfig::default_arm(0xB1D0).to_settings());
    rig.run_for(1_000);
    assert!(matches!(
        rig.host.replies_to(seq).as_slice(),
        [MasterToHost::Error {
            code: ErrorCode::Unsupported,
            ..
        }]
    ));
    assert_eq!(rig.master.take_master_save(), None);
}

#[test]
fn a_retransmitted_save_is_written_once_and_gets_the_same_ack() {
    let mut rig = rig_with_store(ConfigSource::Stored);
    let settings = settings_with_watchdog(&rig, 300);
    let seq = save(&mut rig, settings.clone());
    rig.run_for(500);
    assert!(rig.master.take_master_save().is_some());
    // The host times out and sends the same frame while the board writes.
    let now = rig.now_us();
    rig.host.send_seq(
        &mut rig.master,
        seq,
        HostToMaster::SaveMasterConfig {
            settings: settings.clone(),
        },
        now,
    );
    assert_eq!(rig.master.take_master_save(), None);
    let now = rig.now_us();
    rig.master.master_save_done(Ok(()), now);
    rig.run_for(500);
    // And once more after the Ack: the cached Ack, no second write.
    let now = rig.now_us();
    rig.host.send_seq(
        &mut rig.master,
        seq,
        HostToMaster::SaveMasterConfig { settings },
        now,
    );
    rig.run_for(500);
    assert_eq!(rig.master.take_master_save(), None);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![
            MasterToHost::Ack { reply_to: seq },
            MasterToHost::Ack { reply_to: seq }
        ]
    );
}

#[test]
fn a_failed_write_is_reported_and_nothing_is_pending() {
    let mut rig = rig_with_store(ConfigSource::Stored);
    let seq = {
        let s = settings_with_watchdog(&rig, 300);
        save(&mut rig, s)
    };
    rig.run_for(500);
    assert!(rig.master.take_master_save().is_some());
    let now = rig.now_us();
    rig.master
        .master_save_done(Err(MasterSaveError::Flash), now);
    rig.run_for(500);
    assert_eq!(
        rig.host.replies_to(seq),
        vec![MasterToHost::Error {
            reply_to: seq,
            code: ErrorCode::StoreFailed,
            joint: None,
            detail: 1,
        }]
    );
    let read = rig.send(HostToMaster::ReadMasterConfig);
    rig.run_for(500);
    assert!(matches!(
        rig.host.replies_to(read).as_slice(),
        [MasterToHost::MasterConfig {
            restart_pending: false,
            ..
        }]
    ));
}

#[test]
fn a_corrupt_stored_copy_is_reported_once_after_the_first_hello() {
    let mut rig = Rig::new(6);
    rig.master.set_config_source(ConfigSource::DefaultsCorrupt);
    rig.connect();
    let reports = |rig: &Rig| {
        rig.host
            .replies()
            .iter()
            .filter(|m| {
                **m == MasterToHost::MasterConfigDefaults {
                    source: ConfigSource::DefaultsCorrupt,
                }
            })
            .count()
    };
    assert_eq!(reports(&rig), 1);
    let now = rig.now_us();
    rig.host.hello(&mut rig.master, now);
    rig.run_for(1_000);
    assert_eq!(reports(&rig), 1, "reported once, not on every Hello");
}
