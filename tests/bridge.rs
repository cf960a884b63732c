//! The Zenoh bridge (`obsloop bridge`, `gains push --zenoh`, `watch`): gain sets in, status and
//! estimates out, refusals with reasons, and a far side that dies or freezes without the loop
//! noticing. Zenoh peers meet on 127.0.0.1 only (multicast scouting off), on a port each test
//! picks free; the remote ends open no iceoryx2 node at all, so they share nothing with the
//! loop's host but the TCP link.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Output, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use common::pty::{Pty, shell_quote};
use common::{obsloop, out_dir, run_id, shm_entries};
use obsloop::bridge::auth::{PeerKeys, sign};
use obsloop::bridge::gate::GainGate;
use obsloop::bridge::wire::{GainSetBody, RefusalReason, SignedGains};

/// The loop tests share two cores: one loop at a time.
static SERIAL: Mutex<()> = Mutex::new(());

const KEY_WS: &str = "d29ya3N0YXRpb24ta2V5LTAxMjM0NTY3ODlhYmNkZWY="; // 32 bytes
const KEY_OTHER: &str = "b3RoZXItcGVlci1rZXktMDEyMzQ1Njc4OWFiY2RlZg==";

fn keys_file(dir: &Path, name: &str, peers: &[(&str, &str)]) -> PathBuf {
    let p = dir.join(name);
    let mut text = String::from("[peers]\n");
    for (n, k) in peers {
        text += &format!("{n} = \"{k}\"\n");
    }
    std::fs::write(&p, text).unwrap();
    p
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn gains_file(dir: &Path, name: &str, k1: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(
        &p,
        format!("[gains]\nk1 = {k1}\nk2 = [1.0, 1.0]\nk3 = [1.0, 1.0]\nk4 = [0.5, 0.5]\n"),
    )
    .unwrap();
    p
}

fn spawn_run(id: &str, dir: &Path, duration: &str) -> Child {
    std::fs::create_dir_all(dir).unwrap();
    obsloop()
        .args([
            "run",
            "--duration",
            duration,
            "--gain-delay",
            "0.2",
            "--json",
        ])
        .args(["--run-id", id, "--out"])
        .arg(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// Waits until the run's controller is up (it creates the status board the bridge reads).
fn wait_live(id: &str, dir: &Path) {
    let until = Instant::now() + Duration::from_secs(20);
    while !dir.join("controller.ready").exists() {
        assert!(Instant::now() < until, "run {id} never came up");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn summary(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "obsloop run failed:\n{}",
        text(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn swapped_versions(s: &serde_json::Value) -> Vec<u64> {
    s["gain_swaps"]
        .as_array()
        .unwrap()
        .iter()
        .map(|w| w["version"].as_u64().unwrap())
        .collect()
}

#[test]
fn a_remote_gain_set_arrives_over_zenoh_and_is_swapped_in_and_bad_ones_are_refused() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("bridge");
    let dir = out_dir(&id);
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let run = spawn_run(&id, &dir, "5");
    let accept = keys_file(&dir, "accept.toml", &[("ws", KEY_WS)]);
    let wrong_key = keys_file(&dir, "wrong.toml", &[("ws", KEY_OTHER)]);
    let stranger = keys_file(&dir, "stranger.toml", &[("stranger", KEY_OTHER)]);
    wait_live(&id, &dir);
    let bridge = obsloop()
        .args([
            "bridge",
            "--run-id",
            &id,
            "--zenoh-listen",
            &ep,
            "--json",
            "--accept",
        ])
        .arg(&accept)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let watch = obsloop()
        .args(["watch", "--run-id", &id, "--zenoh", &ep, "--duration", "3"])
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(900)); // the optimiser's v1 is in by now
    let push = |file: &Path, keys: &Path, peer: &str, extra: &[&str]| {
        obsloop()
            .args([
                "gains", "push", "--run-id", &id, "--zenoh", &ep, "--peer", peer,
            ])
            .arg("--key-file")
            .arg(keys)
            .args(extra)
            .arg(file)
            .output()
            .unwrap()
    };
    let good = gains_file(&dir, "good.toml", "[0.4, 0.2]");
    let ok = push(&good, &accept, "ws", &[]);
    assert!(ok.status.success(), "push failed: {}", text(&ok.stderr));
    assert!(
        text(&ok.stdout).contains("took effect at tick"),
        "{}",
        text(&ok.stdout)
    );

    // Refused at the bridge, each with its reason: a replayed version, a wrong key, a peer the
    // bridge does not accept; refused by the controller's own validation: k1 < 0.
    let replay = push(&good, &accept, "ws", &["--version", "2"]);
    assert_eq!(replay.status.code(), Some(1));
    assert!(
        text(&replay.stderr).contains("stale_version"),
        "{}",
        text(&replay.stderr)
    );
    let forged = push(&good, &wrong_key, "ws", &[]);
    assert!(
        text(&forged.stderr).contains("bad_signature"),
        "{}",
        text(&forged.stderr)
    );
    let unknown = push(&good, &stranger, "stranger", &[]);
    assert!(
        text(&unknown.stderr).contains("unknown_peer"),
        "{}",
        text(&unknown.stderr)
    );
    let bad = gains_file(&dir, "bad.toml", "[-0.4, 0.2]");
    let invalid = push(&bad, &accept, "ws", &[]);
    assert_eq!(invalid.status.code(), Some(2));
    assert!(
        text(&invalid.stderr).contains("gains.k1[0]"),
        "{}",
        text(&invalid.stderr)
    );

    let s = summary(&run.wait_with_output().unwrap());
    assert_eq!(swapped_versions(&s), [1, 2]);
    assert_eq!(s["gain_version_final"], 2);
    let b = bridge.wait_with_output().unwrap();
    assert!(b.status.success(), "bridge: {}", text(&b.stderr));
    let report: serde_json::Value = serde_json::from_slice(&b.stdout).unwrap();
    assert_eq!(report["stopped_because"], "the run ended");
    assert_eq!(report["gain_sets_forwarded"], 2); // the good one and the invalid one
    for reason in ["stale_version", "bad_signature", "unknown_peer"] {
        assert_eq!(report["refused"][reason], 1, "{report}");
    }
    // The far side saw estimates and the status of the pushed set.
    let w = text(&watch.wait_with_output().unwrap().stdout);
    let lines: Vec<serde_json::Value> = w
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert!(
        lines.iter().filter(|l| l["topic"] == "estimate").count() >= 10,
        "{w}"
    );
    assert!(
        lines.iter().any(|l| l["topic"] == "gain_status"
            && l["version"] == 2
            && l["outcome"] == "in_effect"),
        "{w}"
    );
    assert!(
        shm_entries(&id).is_empty(),
        "left behind: {:?}",
        shm_entries(&id)
    );
}

#[test]
fn a_dead_or_frozen_far_side_and_bridge_leave_the_loop_alone_and_the_bridge_reconnects() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("bridge-stall");
    let dir = out_dir(&id);
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let run = spawn_run(&id, &dir, "7");
    let watcher = |secs: &str| {
        obsloop()
            .args([
                "watch",
                "--run-id",
                &id,
                "--zenoh-listen",
                &ep,
                "--duration",
                secs,
            ])
            .stdout(Stdio::piped())
            .spawn()
            .unwrap()
    };
    let mut first = watcher("30");
    wait_live(&id, &dir);
    // The bridge dials the far side (which listens), so it is the bridge that must reconnect.
    let bridge = obsloop()
        .args(["bridge", "--run-id", &id, "--zenoh", &ep, "--json"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(1500));
    first.kill().unwrap(); // the far side dies mid-stream
    let before = text(&first.wait_with_output().unwrap().stdout);
    assert!(
        before.contains("\"estimate\""),
        "nothing arrived before the kill: {before}"
    );
    let pid = bridge.id().to_string();
    let signal = |s: &str| {
        assert!(
            std::process::Command::new("kill")
                .args([s, &pid])
                .status()
                .unwrap()
                .success()
        )
    };
    signal("-STOP"); // the bridge freezes for a second
    std::thread::sleep(Duration::from_millis(1000));
    signal("-CONT");
    let second = watcher("3").wait_with_output().unwrap(); // the far side comes back
    let after = text(&second.stdout);
    assert!(
        after.contains("\"estimate\""),
        "the bridge did not reconnect: {after}"
    );

    let s = summary(&run.wait_with_output().unwrap());
    assert_eq!(s["ticks"], 7000);
    assert_eq!(s["lost_samples"], 0);
    assert_eq!(swapped_versions(&s), [1], "gains changed: {s}");
    // No process died or was restarted (a stale input from host noise is the host's, not ours).
    let deaths = s["faults"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f["kind"] == "death")
        .count();
    assert_eq!(deaths, 0, "{s}");
    assert!(
        s["processes"]
            .as_array()
            .unwrap()
            .iter()
            .all(|p| p["exit_code"] == 0 && p["restarts"] == 0),
        "{s}"
    );
    let b = bridge.wait_with_output().unwrap();
    assert!(b.status.success(), "bridge: {}", text(&b.stderr));
    assert!(
        shm_entries(&id).is_empty(),
        "left behind: {:?}",
        shm_entries(&id)
    );
}

fn signed(peer: &str, key_b64: &str, body: &GainSetBody) -> Vec<u8> {
    use base64::Engine;
    let key = base64::engine::general_purpose::STANDARD
        .decode(key_b64)
        .unwrap();
    let body = serde_json::to_string(body).unwrap();
    let s = SignedGains {
        peer: peer.into(),
        mac: sign(&key, body.as_bytes()),
        body,
    };
    serde_json::to_vec(&s).unwrap()
}

fn body(run: &str, version: u64, k1: Vec<f64>) -> GainSetBody {
    GainSetBody {
        run_id: run.into(),
        version,
        t_pub_ns: 0,
        k2: vec![1.0; k1.len()],
        k3: vec![1.0; k1.len()],
        k4: vec![0.5; k1.len()],
        k1,
    }
}

#[test]
fn the_gate_refuses_each_bad_gain_set_with_its_reason_and_counts_it() {
    let dir = out_dir(&run_id("gate"));
    std::fs::create_dir_all(&dir).unwrap();
    let peers = PeerKeys::load(&keys_file(&dir, "k.toml", &[("ws", KEY_WS)])).unwrap();
    let mut gate = GainGate::new("r1", peers);
    let reason = |r: Result<_, obsloop::bridge::wire::Refusal>| r.unwrap_err().reason;
    let good = signed("ws", KEY_WS, &body("r1", 3, vec![0.4, 0.2]));
    let m = gate.admit(&good, 2).unwrap();
    assert_eq!((m.version, m.inputs, m.k[0][0]), (3, 2, 0.4));
    assert_eq!(reason(gate.admit(&good, 2)), RefusalReason::StaleVersion); // replayed
    let older = signed("ws", KEY_WS, &body("r1", 2, vec![0.4, 0.2]));
    assert_eq!(reason(gate.admit(&older, 0)), RefusalReason::StaleVersion); // out of order
    let taken = signed("ws", KEY_WS, &body("r1", 5, vec![0.4, 0.2]));
    assert_eq!(reason(gate.admit(&taken, 5)), RefusalReason::StaleVersion); // a local push took 5
    let forged = signed("ws", KEY_OTHER, &body("r1", 6, vec![0.4, 0.2]));
    assert_eq!(reason(gate.admit(&forged, 0)), RefusalReason::BadSignature);
    let mut tampered: SignedGains =
        serde_json::from_slice(&signed("ws", KEY_WS, &body("r1", 6, vec![0.4]))).unwrap();
    tampered.body = tampered.body.replace("0.4", "9.4");
    let tampered = serde_json::to_vec(&tampered).unwrap();
    assert_eq!(
        reason(gate.admit(&tampered, 0)),
        RefusalReason::BadSignature
    );
    let stranger = signed("mallory", KEY_WS, &body("r1", 6, vec![0.4, 0.2]));
    assert_eq!(reason(gate.admit(&stranger, 0)), RefusalReason::UnknownPeer);
    let elsewhere = signed("ws", KEY_WS, &body("r2", 6, vec![0.4, 0.2]));
    assert_eq!(reason(gate.admit(&elsewhere, 0)), RefusalReason::WrongRun);
    let mut ragged = body("r1", 6, vec![0.4, 0.2]);
    ragged.k3.pop();
    assert_eq!(
        reason(gate.admit(&signed("ws", KEY_WS, &ragged), 0)),
        RefusalReason::BadShape
    );
    let huge = signed("ws", KEY_WS, &body("r1", 6, vec![0.1; 1000]));
    assert_eq!(reason(gate.admit(&huge, 0)), RefusalReason::BadShape);
    assert_eq!(
        reason(gate.admit(b"{not json", 0)),
        RefusalReason::Malformed
    );
    assert_eq!(
        reason(gate.admit(br#"{"peer":"ws","body":"x","mac":"y"}"#, 0)),
        RefusalReason::BadSignature
    );
    let unsigned_garbage = {
        use base64::Engine;
        let key = base64::engine::general_purpose::STANDARD
            .decode(KEY_WS)
            .unwrap();
        serde_json::to_vec(&SignedGains {
            peer: "ws".into(),
            mac: sign(&key, b"[1,2]"),
            body: "[1,2]".into(),
        })
        .unwrap()
    };
    assert_eq!(
        reason(gate.admit(&unsigned_garbage, 0)),
        RefusalReason::Malformed
    );
    // A good one still passes after all that, and every refusal was counted by its reason.
    let next = signed("ws", KEY_WS, &body("r1", 7, vec![0.5, 0.1]));
    assert_eq!(gate.admit(&next, 0).unwrap().version, 7);
    assert_eq!(gate.accepted(), 2);
    let counts = gate.refused();
    let want = [
        ("stale_version", 3),
        ("bad_signature", 3),
        ("unknown_peer", 1),
        ("wrong_run", 1),
        ("bad_shape", 2),
        ("malformed", 2),
    ];
    for (r, n) in want {
        assert_eq!(counts.get(r).copied(), Some(n), "{r}: {counts:?}");
    }
    assert_eq!(RefusalReason::ALL.len(), want.len());
}

#[test]
fn a_keys_file_with_a_short_or_broken_key_is_refused_naming_the_peer() {
    let dir = out_dir(&run_id("keys"));
    std::fs::create_dir_all(&dir).unwrap();
    let short = keys_file(&dir, "short.toml", &[("ws", "c2hvcnQ=")]);
    let e = PeerKeys::load(&short).unwrap_err().to_string();
    assert!(e.contains("peers.ws") && e.contains("at least 16"), "{e}");
    let broken = keys_file(&dir, "broken.toml", &[("ws", "!!!")]);
    let e = PeerKeys::load(&broken).unwrap_err().to_string();
    assert!(e.contains("peers.ws") && e.contains("base64"), "{e}");
    let out = obsloop()
        .args([
            "bridge",
            "--run-id",
            "x",
            "--zenoh",
            "tcp/127.0.0.1:1",
            "--accept",
        ])
        .arg(&short)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", text(&out.stderr));
    let out = obsloop()
        .args(["bridge", "--run-id", "x"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(
        text(&out.stderr).contains("--zenoh"),
        "{}",
        text(&out.stderr)
    );
}

/// The plant row's tick count on a captured `top` screen.
fn plant_ticks(lines: &[String]) -> Option<u64> {
    let row = lines
        .iter()
        .find(|l| l.trim_start_matches('│').trim_start().starts_with("plant "))?;
    row.trim_start_matches('│')
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

#[test]
fn obsloop_top_over_zenoh_shows_the_remote_loop_live() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("bridge-top");
    let dir = out_dir(&id);
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let run = spawn_run(&id, &dir, "6");
    wait_live(&id, &dir);
    let bridge = obsloop()
        .args(["bridge", "--run-id", &id, "--zenoh-listen", &ep])
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    let bin = shell_quote(env!("CARGO_BIN_EXE_obsloop"));
    let term = Pty::start(&format!(
        "{bin} top --run-id {id} --zenoh {ep}; echo \"top exited $?\"; sleep 60"
    ));
    let full = |l: &[String]| {
        ["sensor", "ekf", "controller"]
            .iter()
            .all(|s| l.iter().any(|r| r.contains(s)))
            && plant_ticks(l).is_some_and(|t| t > 0)
    };
    let first = term.wait_for("top --zenoh never showed the stages", full);
    std::thread::sleep(Duration::from_millis(600));
    let second = term.wait_for("top --zenoh lost its rows", full);
    eprintln!("obsloop top --zenoh, captured:\n{}", second.join("\n"));
    assert!(
        plant_ticks(&second) > plant_ticks(&first),
        "ticks did not advance"
    );
    let end = term.wait_for("top --zenoh did not end with the loop", |l| {
        l.iter().any(|l| l.starts_with("top exited"))
    });
    assert!(
        end.iter().any(|l| l == "top exited 0"),
        "{}",
        end.join("\n")
    );
    drop(term);
    summary(&run.wait_with_output().unwrap());
    assert!(bridge.wait_with_output().unwrap().status.success());
}
