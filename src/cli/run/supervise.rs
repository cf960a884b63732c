//! Starting the run's processes and watching them: each child is waited for on its own thread,
//! so a death is seen the moment it happens. A dead process is reported (which, how, at which
//! tick), the run's dead iceoryx2 nodes are cleaned up so the survivors stop counting it, and
//! under `--restart` it is started again with the same arguments. A plant death ends the run:
//! the plant is the loop's clock and its state.

use obsloop::runtime::StageTopics;
use obsloop::runtime::run_dir::RunDir;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::PathBuf;
use std::process::{Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use iceoryx2::config::Config;
use obsloop::fault::FaultKind;
use obsloop::runtime::report::{ProcessEnd, RunSummary};
use obsloop::runtime::schedule::OffTick;
use obsloop::runtime::telemetry::plant_clock;
use obsloop::runtime::{Process, clock, shm, signal, topics};

use super::summary::{LauncherFault, summarise};
use super::{CliError, Plan, external, service_binary, write_run_info};

use obsloop::runtime::run_dir::LIVE_LOG;

/// A process that keeps dying is given up on after this many restarts.
pub const MAX_RESTARTS: u32 = 5;

/// How long the recorder may take to drain its queues after the loop's stages have exited
/// (it exits by itself once it has recorded the last tick) before it is told to stop.
const RECORDER_GRACE: Duration = Duration::from_secs(3);

/// Whether this process may use SCHED_FIFO (tried on itself, then undone).
fn realtime_permitted() -> Result<(), String> {
    let fifo = libc::sched_param { sched_priority: 1 };
    // SAFETY: pid 0 = this thread; params outlive the calls.
    unsafe {
        if libc::sched_setscheduler(0, libc::SCHED_FIFO, &fifo) != 0 {
            return Err(std::io::Error::last_os_error().to_string());
        }
        let other = libc::sched_param { sched_priority: 0 };
        libc::sched_setscheduler(0, libc::SCHED_OTHER, &other);
    }
    Ok(())
}

/// Lets this process (and so every child) run on every online core, whatever mask it was
/// started with: the layout pins each stage itself.
fn widen_affinity() {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; CPU_SET stays within it.
    unsafe {
        let n = libc::sysconf(libc::_SC_NPROCESSORS_ONLN).max(1) as usize;
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for c in 0..n.min(libc::CPU_SETSIZE as usize) {
            libc::CPU_SET(c, &mut set);
        }
        libc::sched_setaffinity(0, size_of::<libc::cpu_set_t>(), &set);
    }
}

/// Asks the kernel to keep every core out of deep idle states for as long as the returned file
/// is open (PM QoS, as cyclictest does): an idle core that halts is slow to wake (docs/loop.md,
/// "Wait strategies"). Fails (with the reason) where not permitted.
fn hold_cpu_dma_latency() -> Result<std::fs::File, String> {
    use std::io::Write;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")
        .map_err(|e| e.to_string())?;
    f.write_all(&0i32.to_ne_bytes())
        .map_err(|e| e.to_string())?;
    Ok(f)
}

fn send_signal(pid: u32, sig: libc::c_int) {
    // SAFETY: plain kill(2) on a child's pid, which stays ours until its waiter thread reaps it.
    unsafe { libc::kill(pid as libc::pid_t, sig) };
}

/// One of the run's processes: its current instance and what became of the earlier ones.
struct Proc {
    name: Process,
    bin: PathBuf,
    pid: u32,
    restarts: u32,
    /// The current instance's exit, once it has exited.
    exit: Option<ExitStatus>,
}

/// A child's exit, sent by its waiter thread: (index, pid, status, CLOCK_MONOTONIC ns).
type Exit = (usize, u32, std::io::Result<ExitStatus>, u64);

fn spawn(
    plan: &Plan,
    bin: &PathBuf,
    seed_offset: u64,
    index: usize,
    tx: &mpsc::Sender<Exit>,
) -> Result<u32, CliError> {
    let mut cmd = Command::new(bin);
    cmd.args(plan.s.service_command_line(seed_offset))
        .stdin(Stdio::null())
        .stdout(Stdio::null());
    // Under `--live` the terminal is the view's: the processes' messages go to a file.
    if plan.live {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(RunDir::new(&plan.s.out).live_log())
            .map_err(|e| CliError::Failed(format!("cannot open {LIVE_LOG}: {e}")))?;
        cmd.stderr(log);
    }
    // SAFETY: prctl is async-signal-safe; nothing else runs between fork and exec.
    unsafe {
        cmd.pre_exec(|| {
            // If the launcher dies, its children are told to stop rather than run on orphaned.
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
            Ok(())
        });
    }
    let mut child = cmd
        .spawn()
        .map_err(|e| CliError::Failed(format!("cannot start {}: {e}", bin.display())))?;
    let pid = child.id();
    let tx = tx.clone();
    std::thread::spawn(move || {
        let st = child.wait();
        let _ = tx.send((index, pid, st, clock::now_ns()));
    });
    Ok(pid)
}

fn describe(st: &ExitStatus) -> String {
    match (st.code(), st.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (None, Some(s)) => format!("signal {s}"),
        _ => "unknown exit".into(),
    }
}

/// Real-time priority and the cores' idle states, as far as permitted: returns the file that
/// holds `/dev/cpu_dma_latency` for the run.
fn prepare_host(plan: &mut Plan) -> Option<std::fs::File> {
    if plan.s.rt
        && let Err(e) = realtime_permitted()
    {
        eprintln!(
            "obsloop run: warning: SCHED_FIFO not permitted ({e}); running without real-time priority"
        );
        plan.s.rt = false;
    }
    if !plan.s.rt {
        return None;
    }
    hold_cpu_dma_latency()
        .map_err(|e| eprintln!("obsloop run: warning: cannot hold /dev/cpu_dma_latency at 0 ({e}); cores may idle deeply"))
        .ok()
}

/// One SCHED_IDLE busy loop pinned to each core while it lives: a core never halts, so waking
/// a stage on it costs no exit from an idle state. Any other task preempts these at once.
struct KeepAwake {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    threads: Vec<std::thread::JoinHandle<()>>,
}

impl KeepAwake {
    fn start() -> Self {
        use std::sync::atomic::{AtomicBool, Ordering};
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let threads = (0..obsloop::runtime::placement::num_cores())
            .map(|core| {
                let stop = stop.clone();
                std::thread::spawn(move || {
                    let param = libc::sched_param { sched_priority: 0 };
                    // SAFETY: this thread's own policy; `param` outlives the call.
                    unsafe { libc::sched_setscheduler(0, libc::SCHED_IDLE, &param) };
                    obsloop::runtime::placement::pin(core);
                    while !stop.load(Ordering::Relaxed) {
                        std::hint::spin_loop();
                    }
                })
            })
            .collect();
        Self { stop, threads }
    }
}

impl Drop for KeepAwake {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// `summary.json`, its space taken at the start so that a full disk cannot lose it: a
/// placeholder whose verdict is `failed` (what a launcher killed before the end leaves),
/// padded to [`SUMMARY_RESERVE`] bytes, overwritten in place at the end.
struct SummaryFile(std::fs::File);

/// Bytes reserved for `summary.json`: above the largest summary its capped lists allow
/// (each process's faults, the swaps, the replans), about 400 KB pretty-printed.
const SUMMARY_RESERVE: usize = 1 << 20;

impl SummaryFile {
    fn reserve(dir: &std::path::Path, run_id: &str) -> std::io::Result<Self> {
        use std::io::Write;
        let mut f = std::fs::File::create(RunDir::new(dir).summary())?;
        let placeholder = serde_json::json!({
            "run_id": run_id,
            "verdict": "failed",
            "reasons": [{"verdict": "failed", "reason": "the launcher ended before writing the summary"}],
        })
        .to_string();
        let mut buf = vec![b' '; SUMMARY_RESERVE.max(placeholder.len() + 1)];
        buf[..placeholder.len()].copy_from_slice(placeholder.as_bytes());
        let last = buf.len() - 1;
        buf[last] = b'\n';
        f.write_all(&buf)?;
        f.sync_data()?;
        Ok(Self(f))
    }

    /// Overwrites the placeholder with `text` and cuts the file to it.
    fn write(self, text: &str) -> std::io::Result<()> {
        use std::os::unix::fs::FileExt;
        self.0.write_all_at(text.as_bytes(), 0)?;
        self.0.set_len(text.len() as u64)?;
        self.0.sync_data()
    }
}

/// The launcher's view of a run in progress.
struct Supervisor {
    plan: Plan,
    config: Config,
    procs: Vec<Proc>,
    tx: mpsc::Sender<Exit>,
    rx: mpsc::Receiver<Exit>,
    faults: Vec<LauncherFault>,
    terminated_at: Option<Instant>,
    /// When every loop stage had exited.
    loop_done_at: Option<Instant>,
    optimiser_stopped: bool,
    recorder_stopped: bool,
    killed: bool,
    external: Option<external::ExternalWatch>,
}

impl Supervisor {
    fn new(plan: Plan) -> Result<Self, CliError> {
        let config = topics::config(&plan.s.run_id)?;
        let (tx, rx) = mpsc::channel::<Exit>();
        Ok(Self {
            plan,
            config,
            procs: Vec::new(),
            tx,
            rx,
            faults: Vec::new(),
            terminated_at: None,
            loop_done_at: None,
            optimiser_stopped: false,
            recorder_stopped: false,
            killed: false,
            external: None,
        })
    }

    fn signal_running(&self, sig: libc::c_int) {
        for p in self.procs.iter().filter(|p| p.exit.is_none()) {
            send_signal(p.pid, sig);
        }
    }

    /// Opens the watch on the outside stages, starts every process and waits for the outside
    /// ones to connect; on failure stops those already started.
    fn start(&mut self) -> Result<(), CliError> {
        // Always, so `obsloop schema --run-id` has the run's parameters and every wake counter
        // exists before any process (or a stage between two outside ones) needs it.
        write_run_info(&self.plan)?;
        obsloop::runtime::wake::create_all(&self.plan.s.run_id)?;
        if !self.plan.external.is_empty() {
            self.external = Some(external::ExternalWatch::open(&self.plan)?);
        }
        self.start_all()?;
        self.connect_external()
    }

    /// Starts every process; on failure stops those already started.
    fn start_all(&mut self) -> Result<(), CliError> {
        let started = self.plan.started();
        let bins: Vec<PathBuf> = started
            .iter()
            .map(|&p| service_binary(p))
            .collect::<Result<_, _>>()?;
        for (i, (name, bin)) in started.into_iter().zip(bins).enumerate() {
            match spawn(&self.plan, &bin, 0, i, &self.tx) {
                Ok(pid) => self.procs.push(Proc {
                    name,
                    bin,
                    pid,
                    restarts: 0,
                    exit: None,
                }),
                Err(e) => {
                    self.stop_started();
                    return Err(e);
                }
            }
        }
        Ok(())
    }

    /// The plant, built-in or external, is gone: it is the loop's clock and state, so the run
    /// stops.
    fn stop_without_plant(&mut self) {
        eprintln!("obsloop run: the plant is the loop; stopping the run");
        self.terminated_at.get_or_insert(Instant::now());
        self.signal_running(libc::SIGTERM);
    }

    /// Stops every process started so far and waits for them.
    fn stop_started(&mut self) {
        self.signal_running(libc::SIGTERM);
        while self.procs.iter().any(|p| p.exit.is_none()) {
            let Ok((i, _, st, _)) = self.rx.recv() else {
                break;
            };
            self.procs[i].exit = st.ok();
        }
    }

    /// Waits for the external roles to publish; on a timeout stops the others and fails.
    fn connect_external(&mut self) -> Result<(), CliError> {
        let Some(ext) = self.external.as_mut() else {
            return Ok(());
        };
        external::announce(&self.plan);
        let Err(e) = ext.wait_connected(&self.plan) else {
            return Ok(());
        };
        self.external = None;
        self.stop_started();
        shm::cleanup_dead_nodes(&self.config);
        shm::remove_run_segments(std::path::Path::new(shm::SHM_DIR), &self.plan.s.run_id);
        Err(e)
    }

    /// An external role stopped publishing: recorded as its death; the plant's ends the run.
    /// One that went silent with its publisher alive is told to stop, then treated the same.
    fn watch_external(&mut self) {
        let Some(ext) = self.external.as_mut() else {
            return;
        };
        let found = ext.poll();
        for (role, kind) in found {
            let t_ns = clock::now_ns();
            let service = role
                .output()
                .map(|t| t.service_name(&self.plan.s.run_id))
                .unwrap_or_default();
            let detail = if kind == FaultKind::Silent {
                let pids = self.external.as_ref().map_or(Vec::new(), |e| e.stop(role));
                eprintln!(
                    "obsloop run: the external {role} went silent on {service} with its publisher alive; told pid(s) {pids:?} to stop"
                );
                format!(
                    "published nothing for over {} periods (stale_after) with its publisher alive; told pid(s) {pids:?} to stop",
                    self.plan.s.scenario.runtime.stale_after
                )
            } else {
                eprintln!(
                    "obsloop run: the external {role} is gone (no publisher on {service}); obsloop cannot restart it"
                );
                "external process gone".into()
            };
            self.faults.push(LauncherFault {
                process: role,
                kind,
                t_ns,
                detail,
            });
            if role == Process::Plant && self.terminated_at.is_none() {
                self.stop_without_plant();
            }
        }
    }

    /// Watches until every process has exited.
    fn watch(&mut self) {
        let hard_deadline = Instant::now()
            + Duration::from_secs_f64(
                self.plan.s.duration_s + 45.0 + self.plan.s.connect_timeout_s,
            );
        let mut last_external = Instant::now();
        let mut off = OffTick::new(&self.plan.s.out);
        while self.procs.iter().any(|p| p.exit.is_none()) {
            let timeout = off.next_ns(10_000_000).saturating_sub(clock::now_ns());
            if let Ok((i, pid, st, t_ns)) = self.rx.recv_timeout(Duration::from_nanos(timeout))
                && pid == self.procs[i].pid
            {
                let st = st.unwrap_or_else(|_| ExitStatus::from_raw(1 << 8));
                self.on_exit(i, pid, st, t_ns);
            }
            // A killed external process's ports go only with its node: clean up, then look
            // (a few times a second: a clean-up scans every node of the run).
            if self.external.is_some() && last_external.elapsed() > Duration::from_millis(100) {
                last_external = Instant::now();
                shm::cleanup_dead_nodes(&self.config);
                self.watch_external();
            }
            self.stop_optimiser_after_loop();
            self.enforce_stop(hard_deadline);
        }
        shm::cleanup_dead_nodes(&self.config);
        if let Some(ext) = &mut self.external {
            ext.poll();
        }
        if let Some(ext) = &self.external
            && let Err(e) = ext.write_plant_files(&self.plan.s.out)
        {
            eprintln!("obsloop run: warning: cannot write the external plant's record: {e}");
        }
    }

    fn on_exit(&mut self, i: usize, pid: u32, st: ExitStatus, t_ns: u64) {
        let name = self.procs[i].name;
        let stopping = self.terminated_at.is_some()
            || (name == Process::Optimiser && self.optimiser_stopped)
            || (name == Process::Recorder && self.recorder_stopped);
        if st.success() || stopping {
            self.procs[i].exit = Some(st);
            return;
        }
        let how = describe(&st);
        self.faults.push(LauncherFault {
            process: name,
            kind: FaultKind::Death,
            t_ns,
            detail: how.clone(),
        });
        eprintln!(
            "obsloop run: {name} (pid {pid}) died ({how}) at tick {}",
            plant_clock(&self.plan.s.out).map_or("-".into(), |c| c.tick_at(t_ns).to_string())
        );
        let plant_running = self
            .procs
            .iter()
            .any(|q| q.name == Process::Plant && q.exit.is_none());
        if name == Process::Plant {
            self.procs[i].exit = Some(st);
            self.stop_without_plant();
        } else if self.plan.restart && plant_running && self.procs[i].restarts < MAX_RESTARTS {
            self.restart(i, st);
        } else {
            self.procs[i].exit = Some(st);
        }
        // The survivors' ports stop counting the dead one only once it is cleaned up; done
        // after the restart (which cleans up too), so as not to delay it.
        shm::cleanup_dead_nodes(&self.config);
    }

    fn restart(&mut self, i: usize, st: ExitStatus) {
        let p = &mut self.procs[i];
        p.restarts += 1;
        match spawn(&self.plan, &p.bin, u64::from(p.restarts), i, &self.tx) {
            Ok(new_pid) => {
                p.pid = new_pid;
                self.faults.push(LauncherFault {
                    process: p.name,
                    kind: FaultKind::Restart,
                    t_ns: clock::now_ns(),
                    detail: format!("pid {new_pid}"),
                });
                eprintln!("obsloop run: restarted {} as pid {new_pid}", p.name);
            }
            Err(e) => {
                eprintln!("obsloop run: {e}");
                p.exit = Some(st);
            }
        }
    }

    /// The optimiser runs until told: once every loop stage has exited. The recorder stops by
    /// itself after the last tick, or is told to `RECORDER_GRACE` after the loop.
    fn stop_optimiser_after_loop(&mut self) {
        let loop_done = Process::LOOP
            .iter()
            .filter(|n| !self.plan.external.contains(n))
            .all(|n| self.procs.iter().any(|p| p.name == *n && p.exit.is_some()));
        if !loop_done {
            return;
        }
        let done_at = *self.loop_done_at.get_or_insert_with(Instant::now);
        if !self.optimiser_stopped {
            self.optimiser_stopped = true;
            self.signal(Process::Optimiser, libc::SIGTERM);
        }
        if !self.recorder_stopped && done_at.elapsed() > RECORDER_GRACE {
            self.recorder_stopped = true;
            self.signal(Process::Recorder, libc::SIGTERM);
        }
    }

    /// Signals `name`'s running instance, if any.
    fn signal(&self, name: Process, sig: libc::c_int) {
        if let Some(p) = self
            .procs
            .iter()
            .find(|p| p.name == name && p.exit.is_none())
        {
            send_signal(p.pid, sig);
        }
    }

    /// SIGTERM everyone on Ctrl-C or overrun; SIGKILL whoever ignores it for 5 s.
    fn enforce_stop(&mut self, hard_deadline: Instant) {
        let now = Instant::now();
        if self.terminated_at.is_none() && (signal::stop_requested() || now > hard_deadline) {
            if now > hard_deadline {
                eprintln!("obsloop run: the run overran its time limit; stopping every process");
            }
            self.signal_running(libc::SIGTERM);
            self.terminated_at = Some(now);
        }
        if let Some(t) = self.terminated_at
            && now > t + Duration::from_secs(5)
            && !self.killed
        {
            self.killed = true;
            for p in self.procs.iter().filter(|p| p.exit.is_none()) {
                eprintln!("obsloop run: {} ignored SIGTERM; killing it", p.name);
                send_signal(p.pid, libc::SIGKILL);
            }
        }
    }

    fn ends(&self) -> Vec<ProcessEnd> {
        self.procs
            .iter()
            .map(|p| ProcessEnd {
                name: p.name,
                pid: p.pid,
                exit_code: p.exit.and_then(|s| s.code()),
                restarts: p.restarts,
            })
            .collect()
    }
}

/// A run id that a live process of a run holds, one this run would start itself, is another
/// run's: refused before anything of that run (its ready files, its summary, its shared
/// memory) is touched. An outside process of the id may already be up (`--external`).
fn refuse_live_run(plan: &Plan) -> Result<(), CliError> {
    use iceoryx2::node::{Node, NodeState, NodeView};
    use iceoryx2::prelude::CallbackProgression;
    let ours: Vec<&str> = plan.started().iter().map(|p| p.name()).collect();
    let mut live = None;
    let _ = Node::<obsloop::runtime::Ipc>::list(&topics::config(&plan.s.run_id)?, |state| {
        if let NodeState::Alive(view) = state
            && let Some(d) = view.details()
            && ours.contains(&d.name().as_str())
        {
            live = Some(d.name().as_str().to_string());
        }
        CallbackProgression::Continue
    });
    match live {
        Some(name) => Err(CliError::Input(format!(
            "--run-id {}: a run with this id is live on this machine (its {name}); give another id",
            plan.s.run_id
        ))),
        None => Ok(()),
    }
}

/// Runs the loop and returns its summary: shown by `show` first (stdout needs no disk space),
/// then written to `<run dir>/summary.json` into the space reserved at the start. Once the
/// run directory is prepared, whatever goes wrong (an outside stage that never connects, a
/// payload type that does not match, a process that cannot start) ends in a summary whose
/// verdict says so.
pub fn launch(plan: &Plan, show: &dyn Fn(&RunSummary)) -> Result<RunSummary, CliError> {
    refuse_live_run(plan)?;
    let mut plan = plan.clone();
    let _latency_hold = prepare_host(&mut plan);
    let cleared = shm::clear_crashed_runs();
    if !cleared.is_empty() {
        eprintln!(
            "obsloop run: removed shared memory left by {} crashed run(s): {}",
            cleared.len(),
            cleared.join(", ")
        );
    }
    super::summary::clear_previous(&plan.s.out);
    let file = SummaryFile::reserve(&plan.s.out, &plan.s.run_id)
        .map_err(|e| CliError::Failed(format!("reserve summary.json: {e}")))?;
    widen_affinity();
    let _awake = plan.keep_awake.then(KeepAwake::start);
    signal::install();
    let mut sup = Supervisor::new(plan)?;
    let setup = sup.start().err().map(|e| e.to_string());
    if setup.is_none() {
        let live = sup
            .plan
            .live
            .then(|| crate::cli::top::Live::start(&sup.plan.s.run_id));
        sup.watch();
        if let Some(v) = live {
            v.stop();
        }
    }
    let plan = &sup.plan;
    let ends = sup.ends();
    let mut summary = summarise(
        plan,
        ends,
        &sup.faults,
        signal::stop_requested(),
        setup.as_deref(),
    );
    // Every process has ended, the recorder closed its files: the conversion is offline, after
    // the last tick, never beside it.
    if plan.mcap {
        summary.mcap = Some(super::summary::write_mcap(&plan.s.out));
    }
    show(&summary);
    let text = serde_json::to_string_pretty(&summary).unwrap_or_default();
    if let Err(e) = file.write(&text) {
        eprintln!("obsloop run: cannot write summary.json ({e}); the summary above is complete");
    }
    shm::remove_run_segments(std::path::Path::new(shm::SHM_DIR), &plan.s.run_id);
    // The time series is the built-in plant's, joined with the EKF's.
    if !plan.external.contains(&Process::Plant)
        && let Err(e) = super::summary::merge_time_series(&plan.s.out)
    {
        eprintln!("obsloop run: warning: could not write timeseries.csv: {e}");
    }
    Ok(summary)
}
