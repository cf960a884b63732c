//! The live view as a person sees it, against a running loop (`obsloop run`, a few seconds):
//!
//! - the view rendered on ratatui's `TestBackend` from the run's real telemetry (the board
//!   `obsloop top` draws), two frames apart: every stage has its row, the plant's tick count
//!   advances, the estimate error, observability index and gains lines are filled, and the board
//!   sees the loop end;
//! - `obsloop top` itself in a terminal (a pseudo-terminal of the test's own, its screen read
//!   through a VT100 emulator, tests/common/pty.rs):
//!   the same rows, an advancing tick count, and a clean exit when the loop ends;
//! - `obsloop run --live`: the view while it runs, the summary table after;
//! - a run id with no running loop: a clear error naming it, exit 2.
//!
//! Each test has its own run id; the loops run one at a time. No timing thresholds: waits have
//! generous give-up times and the assertions are on names and counts.

mod common;

use std::process::{Child, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use common::pty::{Pty, shell_quote};
use common::{obsloop, out_dir, run_id, shm_entries};
use obsloop::runtime::top::Board;
use obsloop::runtime::{Process, clock, node};
use obsloop::view::draw;
use ratatui::Terminal;
use ratatui::backend::TestBackend;

static SERIAL: Mutex<()> = Mutex::new(());

/// How long anything here waits before the test gives up.
const PATIENCE: Duration = Duration::from_secs(60);
/// The status lines a running loop's board shows once every stage and the optimiser reported.
const NEEDLES: [&str; 4] = ["‖x̂ − x‖", "λ_min", "gains: v", "Theorem 1 margin of v"];
const STAGES: [&str; 5] = ["plant", "sensor", "ekf", "controller", "e2e"];

/// `obsloop run` of `seconds` at the default rate, in the background.
fn start_loop(id: &str, seconds: &str, extra: &[&str]) -> Child {
    obsloop()
        .args([
            "run",
            "--duration",
            seconds,
            "--gain-delay",
            "0.5",
            "--run-id",
            id,
        ])
        .args(extra)
        .arg("--out")
        .arg(out_dir(id))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start obsloop run")
}

fn finish_loop(child: Child, id: &str) {
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "obsloop run failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let left = shm_entries(id);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}

/// The screen as lines of text.
fn screen(t: &Terminal<TestBackend>) -> Vec<String> {
    let buf = t.backend().buffer();
    (0..buf.area.height)
        .map(|y| {
            (0..buf.area.width)
                .map(|x| buf[(x, y)].symbol())
                .collect::<String>()
        })
        .collect()
}

/// The second column (ticks) of the row of `stage` in a captured screen.
fn ticks_of(lines: &[String], stage: &str) -> Option<u64> {
    lines.iter().find_map(|l| {
        let mut w = l
            .split(|c: char| c.is_whitespace() || c == '│')
            .filter(|w| !w.is_empty());
        (w.next()? == stage).then(|| w.next()?.parse().ok())?
    })
}

fn assert_rows(lines: &[String], what: &str) {
    for stage in STAGES {
        assert!(
            ticks_of(lines, stage).is_some(),
            "{what}: no row with a tick count for {stage}:\n{}",
            lines.join("\n")
        );
    }
}

#[test]
fn the_view_drawn_from_a_running_loop_shows_every_stage_and_advancing_ticks() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("topview");
    let child = start_loop(&id, "5", &[]);
    let node = node::create(&id, "top-test").unwrap();
    let mut board = Board::attach(&node, &id).unwrap();
    let mut term = Terminal::new(TestBackend::new(120, 16)).unwrap();
    let mut frame = || {
        board.poll().unwrap();
        term.draw(|f| draw(f, &board, &id, clock::now_ns()))
            .unwrap();
        (screen(&term), board.estimate_error().is_some())
    };
    // The first frame once every stage has reported and the estimate can be compared.
    let give_up = Instant::now() + PATIENCE;
    let first = loop {
        let (lines, compared) = frame();
        if compared
            && STAGES
                .iter()
                .all(|s| ticks_of(&lines, s).is_some_and(|t| t > 0))
        {
            break lines;
        }
        assert!(
            Instant::now() < give_up,
            "no full frame:\n{}",
            lines.join("\n")
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    std::thread::sleep(Duration::from_millis(600));
    // The optimiser reports once its synthesis and the gain delay are over, which a loaded host
    // can push past the first frames: wait for its line rather than for a fixed time.
    let give_up = Instant::now() + PATIENCE;
    let second = loop {
        let (lines, _) = frame();
        let text = lines.join("\n");
        if NEEDLES.iter().all(|n| text.contains(n)) || Instant::now() > give_up {
            break lines;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    eprintln!(
        "first frame:\n{}\nsecond frame:\n{}",
        first.join("\n"),
        second.join("\n")
    );
    assert_rows(&first, "first frame");
    assert_rows(&second, "second frame");
    let (t1, t2) = (ticks_of(&first, "plant"), ticks_of(&second, "plant"));
    assert!(
        t2 > t1,
        "the plant's tick count did not advance: {t1:?} then {t2:?}"
    );
    let text = second.join("\n");
    for needle in NEEDLES {
        assert!(text.contains(needle), "no `{needle}` line:\n{text}");
    }
    assert!(
        !text.contains("no telemetry"),
        "a stage is missing:\n{text}"
    );
    // The board sees the end of the loop by itself.
    let give_up = Instant::now() + PATIENCE;
    while !board.loop_over() {
        assert!(Instant::now() < give_up, "the board never saw the loop end");
        std::thread::sleep(Duration::from_millis(50));
        board.poll().unwrap();
    }
    let plant = board.latest(Process::Plant).unwrap();
    assert!(plant.is_last());
    assert_eq!(
        plant.ticks, 5000,
        "the plant's last sample counts every tick"
    );
    drop(board);
    drop(node);
    finish_loop(child, &id);
}

#[test]
fn obsloop_top_in_a_terminal_shows_the_stages_and_leaves_with_the_loop() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("toptty");
    let child = start_loop(&id, "6", &[]);
    let bin = shell_quote(env!("CARGO_BIN_EXE_obsloop"));
    let term = Pty::start(&format!(
        "{bin} top --run-id {id} --wait 30; echo \"top exited $?\"; sleep 60"
    ));
    let full = |l: &[String]| STAGES.iter().all(|s| ticks_of(l, s).is_some_and(|t| t > 0));
    let first = term.wait_for("top never showed every stage", full);
    std::thread::sleep(Duration::from_millis(600));
    let second = term.wait_for("top lost its rows", full);
    eprintln!(
        "obsloop top, captured:\n{}\n\n{}",
        first.join("\n"),
        second.join("\n")
    );
    let (t1, t2) = (ticks_of(&first, "plant"), ticks_of(&second, "plant"));
    assert!(
        t2 > t1,
        "the plant's tick count did not advance: {t1:?} then {t2:?}"
    );
    assert!(
        first
            .iter()
            .any(|l| l.contains(&format!("obsloop top: run {id}")))
    );
    let end = term.wait_for("top did not exit with the loop", |l| {
        l.iter().any(|l| l.starts_with("top exited"))
    });
    assert!(
        end.iter().any(|l| l == "top exited 0"),
        "top's exit: {}",
        end.join("\n")
    );
    // The terminal was restored: the view's table is gone from the main screen.
    assert!(
        !end.iter().any(|l| l.contains("p99 1s")),
        "{}",
        end.join("\n")
    );
    drop(term);
    finish_loop(child, &id);
}

#[test]
fn run_live_shows_the_view_then_prints_the_summary() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("live");
    let dir = out_dir(&id);
    let bin = shell_quote(env!("CARGO_BIN_EXE_obsloop"));
    let out = shell_quote(&dir.display().to_string());
    let term = Pty::start(&format!(
        "{bin} run --live --duration 4 --gain-delay 0.5 --run-id {id} --out {out}; \
             echo \"run exited $?\"; sleep 60"
    ));
    let view = term.wait_for("run --live never showed the view", |l| {
        STAGES.iter().all(|s| ticks_of(l, s).is_some())
    });
    assert!(
        view.iter()
            .any(|l| l.contains(&format!("obsloop top: run {id}")))
    );
    let end = term.wait_for("run --live did not end", |l| {
        l.iter().any(|l| l.starts_with("run exited"))
    });
    let text = end.join("\n");
    assert!(text.contains("run exited 0"), "{text}");
    assert!(
        text.contains(&format!("obsloop run {id}: holonomic, 4000 ticks")),
        "{text}"
    );
    assert!(
        !text.contains("p99 1s"),
        "the view was left on screen:\n{text}"
    );
    drop(term);
    let left = shm_entries(&id);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}

#[test]
fn top_of_a_run_that_is_not_running_names_it_and_exits_2() {
    let id = run_id("nosuchrun");
    let out = obsloop()
        .args(["top", "--run-id", &id, "--wait", "0.2"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(
        err.contains(&id) && err.contains("no running loop"),
        "{err}"
    );
    let out = obsloop()
        .args(["top", "--run-id", "bad id!"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("bad id!"), "{err}");
}
