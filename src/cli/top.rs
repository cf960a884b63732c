//! `obsloop top --run-id ID`: the live view of a running loop in the terminal (ratatui,
//! crossterm backend), refreshed at 5 Hz from the run's telemetry topics
//! (`obsloop::runtime::top`). `obsloop run --live` runs the same view in the launcher.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use obsloop::runtime::poll::poll_for;
use obsloop::runtime::top::Board;
use obsloop::runtime::{clock, node, shm, signal, topics};
use obsloop::view::draw;
use ratatui::DefaultTerminal;
use ratatui::crossterm::event::{self, Event, KeyCode, KeyEventKind, KeyModifiers};

use super::CliError;

#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// The run to watch (its `obsloop run --run-id`).
    #[arg(long)]
    pub run_id: String,
    /// Seconds to wait for a process of the run to be alive before giving up.
    #[arg(long, default_value_t = 5.0)]
    pub wait: f64,
    /// Watch a run on another host, through its `obsloop bridge`, instead of shared memory.
    #[cfg(feature = "zenoh")]
    #[command(flatten)]
    pub zenoh: obsloop::bridge::session::ZenohArgs,
}

/// The view's refresh period: 5 Hz.
const REFRESH: Duration = Duration::from_millis(200);

pub fn main(a: Args) -> Result<(), CliError> {
    topics::validate_run_id(&a.run_id)?;
    obsloop::runtime::settings::seconds("--wait", a.wait, true)?;
    #[cfg(feature = "zenoh")]
    if a.zenoh.is_set() {
        signal::install();
        return remote::watch(&a.run_id, &a.zenoh);
    }
    wait_for_run(&a.run_id, a.wait)?;
    signal::install();
    watch(&a.run_id, &AtomicBool::new(false), Interrupt::Quit)
}

/// `top --zenoh`: the same board, fed by the bridge's telemetry instead of shared memory.
#[cfg(feature = "zenoh")]
mod remote {
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::time::{Duration, Instant};

    use obsloop::bridge::session::{ZenohArgs, open};
    use obsloop::bridge::wire::{decode_telemetry, telemetry_key};
    use obsloop::runtime::top::Board;
    use zenoh::Wait;
    use zenoh::handlers::RingChannel;

    use super::{CliError, Interrupt, show};

    /// No telemetry for this long, after some, ends the remote view (10 Hz per process).
    const SILENT_END: Duration = Duration::from_secs(2);

    pub fn watch(run_id: &str, z: &ZenohArgs) -> Result<(), CliError> {
        let session = open(z)?;
        let sub = session
            .declare_subscriber(telemetry_key(run_id, "*"))
            .with(RingChannel::new(256))
            .wait()
            .map_err(|e| CliError::Failed(format!("zenoh subscriber: {e}")))?;
        let done = AtomicBool::new(false);
        let mut last = None;
        let mut poll = |b: &mut Board| {
            while let Ok(Some(s)) = sub.try_recv() {
                if let Some(t) = decode_telemetry(&s.payload().to_bytes()) {
                    b.ingest(t);
                    last = Some(Instant::now());
                }
            }
            // The bridge stops with the run, possibly before the plant's last sample: silence
            // after samples means the run is over (there are no publishers to count from here).
            if last.is_some_and(|t: Instant| t.elapsed() >= SILENT_END) {
                done.store(true, Ordering::Relaxed);
            }
            Ok(())
        };
        show(
            &mut Board::detached(),
            &mut poll,
            run_id,
            &done,
            Interrupt::Quit,
        )
    }
}

/// Waits up to `wait_s` for a live iceoryx2 node of the run; a run that never shows is bad
/// input (its id).
fn wait_for_run(run_id: &str, wait_s: f64) -> Result<(), CliError> {
    let config = topics::config(run_id)?;
    let alive = poll_for(
        Duration::from_secs_f64(wait_s),
        Duration::from_millis(50),
        || shm::any_node_alive(&config).then_some(()),
    );
    alive.ok_or_else(|| {
        CliError::Input(format!(
            "--run-id {run_id}: no running loop has this run id (no live process of it \
             within {wait_s} s; start one with `obsloop run --run-id {run_id}`)"
        ))
    })
}

/// What Ctrl-C in the view does: quit the view (`top`), or stop the run too (`run --live`,
/// where raw mode keeps the key from raising SIGINT itself).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Interrupt {
    Quit,
    StopRun,
}

/// Shows the view until q, Esc, Ctrl-C, a stop signal, the loop's end or `done`; the terminal
/// is restored however it ends.
pub fn watch(run_id: &str, done: &AtomicBool, ctrl_c: Interrupt) -> Result<(), CliError> {
    let node = node::create(run_id, "top")?;
    let mut board = Board::attach(&node, run_id)?;
    let mut poll = |b: &mut Board| b.poll();
    show(&mut board, &mut poll, run_id, done, ctrl_c)
}

/// What refills the board before each frame: the run's topics, or the bridge's Zenoh stream.
type Poll<'a> = dyn FnMut(&mut Board) -> Result<(), obsloop::Error> + 'a;

/// The board in the terminal, refreshed by `poll`, until the view ends; the terminal is restored
/// however it ends.
fn show(
    board: &mut Board,
    poll: &mut Poll,
    run_id: &str,
    done: &AtomicBool,
    ctrl_c: Interrupt,
) -> Result<(), CliError> {
    let mut terminal = ratatui::try_init()
        .map_err(|e| CliError::Failed(format!("cannot set up the terminal: {e}")))?;
    let result = view_loop(&mut terminal, board, poll, run_id, done, ctrl_c);
    ratatui::restore();
    result
}

fn view_loop(
    terminal: &mut DefaultTerminal,
    board: &mut Board,
    poll: &mut Poll,
    run_id: &str,
    done: &AtomicBool,
    ctrl_c: Interrupt,
) -> Result<(), CliError> {
    let io = |e: std::io::Error| CliError::Failed(format!("terminal: {e}"));
    loop {
        poll(board)?;
        let over = board.loop_over() || done.load(Ordering::Relaxed);
        terminal
            .draw(|f| draw(f, board, run_id, clock::now_ns()))
            .map_err(io)?;
        if over || signal::stop_requested() {
            return Ok(());
        }
        if event::poll(REFRESH).map_err(io)?
            && let Event::Key(k) = event::read().map_err(io)?
            && k.kind == KeyEventKind::Press
        {
            let interrupt =
                k.code == KeyCode::Char('c') && k.modifiers.contains(KeyModifiers::CONTROL);
            if interrupt && ctrl_c == Interrupt::StopRun {
                // SAFETY: raise(2) on this process, whose handler (`signal`) only sets a flag.
                unsafe { libc::raise(libc::SIGINT) };
            }
            if interrupt || matches!(k.code, KeyCode::Char('q') | KeyCode::Esc) {
                return Ok(());
            }
        }
    }
}

/// `obsloop run --live`: the view on its own thread while the launcher watches the run.
pub struct Live {
    done: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<Result<(), CliError>>,
}

impl Live {
    pub fn start(run_id: &str) -> Self {
        let done = Arc::new(AtomicBool::new(false));
        let (id, flag) = (run_id.to_string(), done.clone());
        let thread = std::thread::spawn(move || watch(&id, &flag, Interrupt::StopRun));
        Self { done, thread }
    }

    /// Closes the view (the run is over) and hands the terminal back.
    pub fn stop(self) {
        self.done.store(true, Ordering::Relaxed);
        match self.thread.join() {
            Ok(Err(e)) => eprintln!("obsloop run: warning: the live view failed: {e}"),
            Err(_) => eprintln!("obsloop run: warning: the live view panicked"),
            Ok(Ok(())) => {}
        }
    }
}
