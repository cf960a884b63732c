//! Unit tests of the message types, names and shared-memory listing.

use crate::pipeline::placement::*;
use crate::transport::shm::*;
use crate::wire::msg::*;
use crate::wire::topics::*;

#[test]
fn runs_are_found_by_their_prefix_and_fresh_ones_spared() {
    let dir = std::env::temp_dir().join(format!("obsloop-runs-in-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for f in [
        "iox2_obsloop.run-a.abc.data",
        "iox2_obsloop.run-a.def.global_mgmt",
        "iox2_obsloop.run_b.x",
        "iox2_other.run-c.x",
        "unrelated",
    ] {
        std::fs::write(dir.join(f), b"").unwrap();
    }
    assert_eq!(runs_in(&dir), ["run-a", "run_b"]);
    let hour = std::time::Duration::from_secs(3600);
    assert!(touched_within(&dir, "run-a", hour));
    assert!(!touched_within(&dir, "run-a", std::time::Duration::ZERO));
    assert!(!touched_within(&dir, "run-c", hour));
    remove_run_segments(&dir, "run-a");
    assert!(!dir.join("iox2_obsloop.run-a.def.global_mgmt").exists());
    assert!(dir.join("iox2_obsloop.run-a.abc.data").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn run_ids_are_checked() {
    assert!(validate_run_id("t-123_a").is_ok());
    // Flag-like ids (`-rp` reached every service's command line as a flag).
    for bad in [
        "",
        "a/b",
        "a b",
        "-rp",
        "--x",
        "_a",
        &"x".repeat(MAX_RUN_ID_LEN + 1),
    ] {
        assert!(validate_run_id(bad).is_err(), "{bad:?}");
    }
}

#[test]
fn names_carry_the_run_id() {
    assert_eq!(Topic::Control.service_name("r1"), "obsloop/r1/control");
}

#[test]
fn values_round_trip_and_length_check() {
    let x = nalgebra::SVector::<f64, 3>::new(1.0, 2.0, 3.0);
    let mut v = Values::default();
    v.set(&x);
    assert_eq!(v.get(nalgebra::Const::<3>), Some(x));
    assert_eq!(v.get(nalgebra::Const::<2>), None);
    assert!(Values::from_slice(&[0.0; MAX_DIM + 1]).is_err());
}

#[test]
fn gains_message_slices_and_reason_truncation() {
    let m = GainsMsg::from_lists(3, [&[1.0, 2.0], &[3.0, 4.0], &[5.0, 6.0], &[7.0, 8.0]]).unwrap();
    assert_eq!(m.slices().unwrap()[2], &[5.0, 6.0]);
    assert!(GainsMsg::from_lists(1, [&[1.0], &[1.0, 2.0], &[1.0], &[1.0]]).is_err());
    let mut s = GainStatusMsg::default();
    s.set_reason(&"é".repeat(REASON_LEN));
    assert!(s.reason().len() <= REASON_LEN && s.reason().chars().all(|c| c == 'é'));
}

/// The second stage of a core wakes well ahead of its core-mate where its poll window still
/// fits in a quarter period, and with it elsewhere (never a few µs ahead).
#[test]
fn second_stages_wake_well_ahead_or_not_at_all() {
    assert_eq!(second_ahead_ns(1_000_000), SECOND_AHEAD_NS);
    assert_eq!(second_ahead_ns(100_000), 0);
    for period in (10_000..20_000_000).step_by(7_919) {
        let ahead = second_ahead_ns(period);
        assert!(ahead == 0 || ahead == SECOND_AHEAD_NS, "period {period}");
        assert!(leads_ns(period).1 + ahead <= period / 4, "period {period}");
    }
}

/// A topic opened for a payload it does not carry is refused before any service is made, naming
/// both payloads; the typed ports open a topic for its own payload.
#[test]
fn a_topic_refuses_a_payload_it_does_not_carry() {
    use crate::transport::ports::{Input, Output, open_topic};
    let id = format!("carry-{}", std::process::id());
    let node = crate::transport::node::create(&id, "carry").unwrap();
    let Err(e) = open_topic::<_, ControlMsg>(&node, &id, Topic::Gains) else {
        panic!("ControlMsg opened on gains");
    };
    let e = e.to_string();
    assert!(e.contains("carries GainsMsg, not ControlMsg"), "{e}");
    let out = Output::<GainsMsg>::open(&node, &id, Topic::Gains, false, "gains").unwrap();
    let sub = Input::<GainsMsg>::open(&node, &id, Topic::Gains, "gains").unwrap();
    let set = GainsMsg::from_lists(7, [&[1.0], &[2.0], &[3.0], &[4.0]]).unwrap();
    out.loan_ahead();
    out.send(set).unwrap();
    assert_eq!(sub.take().unwrap(), Some(set));
    assert!(Input::<TelemetryMsg>::open(&node, &id, Topic::State, "state").is_err());
    drop((out, sub, node));
    remove_run_files(std::path::Path::new("/dev/shm"), &id);
}
