//! Starting the run's processes and watching them: each child is waited for on its own thread,
//! so a death is seen the moment it happens. A dead process is reported (which, how, at which
//! tick), the run's dead iceoryx2 nodes are cleaned up so the survivors stop counting it, and
//! under `--restart` it is started again with the same arguments. A plant death ends the run:
//! the plant is the loop's clock and its state.

use std::collections::BTreeMap;
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::PathBuf;
use std::process::{Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use obsloop::fault::FaultKind;
use obsloop::transport;
use serde_json::Value;

use super::summary::{LauncherFault, summarise};
use super::{CliError, LOOP_PROCESSES, PROCESSES, Plan, service_binary};

// The services' own SIGINT/SIGTERM flag and clock: the launcher stops and timestamps the same
// way they do.
#[allow(dead_code)]
#[path = "../../../services/common/clock.rs"]
mod clock;
#[path = "../../../services/common/signal.rs"]
mod signal;

/// A process that keeps dying is given up on after this many restarts.
pub const MAX_RESTARTS: u32 = 5;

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
/// is open (PM QoS, as cyclictest does): an idle core that halts takes 50–70 µs to wake on this
/// kind of VM, 14–21 µs without deep idle. Fails (with the reason) where not permitted.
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
    name: &'static str,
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
    cmd.args(plan.command_line(seed_offset))
        .stdin(Stdio::null())
        .stdout(Stdio::null());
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

/// Runs the loop and returns the JSON summary (also written to `<run dir>/summary.json`).
pub fn launch(plan: &Plan) -> Result<Value, CliError> {
    let mut plan = plan.clone();
    if plan.rt
        && let Err(e) = realtime_permitted()
    {
        eprintln!(
            "obsloop run: warning: SCHED_FIFO not permitted ({e}); running without real-time priority"
        );
        plan.rt = false;
    }
    let _latency_hold = if plan.rt {
        hold_cpu_dma_latency()
            .map_err(|e| eprintln!("obsloop run: warning: cannot hold /dev/cpu_dma_latency at 0 ({e}); cores may idle deeply"))
            .ok()
    } else {
        None
    };
    let cleared = transport::clear_crashed_runs();
    if !cleared.is_empty() {
        eprintln!(
            "obsloop run: removed shared memory left by {} crashed run(s): {}",
            cleared.len(),
            cleared.join(", ")
        );
    }
    let config =
        transport::config(&plan.run_id).map_err(|e| CliError::Input(format!("--run-id: {e}")))?;
    super::summary::clear_previous(&plan.out);
    let bins: Vec<PathBuf> = PROCESSES
        .iter()
        .map(|n| service_binary(n))
        .collect::<Result<_, _>>()?;
    widen_affinity();
    signal::install();
    let (tx, rx) = mpsc::channel::<Exit>();
    let mut procs: Vec<Proc> = Vec::new();
    for (i, (name, bin)) in PROCESSES.iter().zip(&bins).enumerate() {
        match spawn(&plan, bin, 0, i, &tx) {
            Ok(pid) => procs.push(Proc {
                name,
                bin: bin.clone(),
                pid,
                restarts: 0,
                exit: None,
            }),
            Err(e) => {
                for p in &procs {
                    send_signal(p.pid, libc::SIGTERM);
                }
                while procs.iter().any(|p| p.exit.is_none()) {
                    let Ok((i, _, st, _)) = rx.recv() else { break };
                    procs[i].exit = st.ok();
                }
                return Err(e);
            }
        }
    }

    let mut faults: Vec<LauncherFault> = Vec::new();
    let hard_deadline = Instant::now() + Duration::from_secs_f64(plan.duration_s + 45.0);
    let mut terminated_at: Option<Instant> = None;
    let mut optimiser_stopped = false;
    let mut killed = false;
    while procs.iter().any(|p| p.exit.is_none()) {
        if let Ok((i, pid, st, t_ns)) = rx.recv_timeout(Duration::from_millis(10)) {
            if pid != procs[i].pid {
                continue;
            }
            let st = st.unwrap_or_else(|_| ExitStatus::from_raw(1 << 8));
            let name = procs[i].name;
            let stopping = terminated_at.is_some() || (name == "optimiser" && optimiser_stopped);
            if st.success() || stopping {
                procs[i].exit = Some(st);
            } else {
                let how = describe(&st);
                faults.push(LauncherFault {
                    process: name,
                    kind: FaultKind::Death,
                    t_ns,
                    detail: how.clone(),
                });
                eprintln!(
                    "obsloop run: {name} (pid {pid}) died ({how}) at tick {}",
                    super::summary::plant_clock(&plan.out)
                        .map_or("-".into(), |c| c.tick_at(t_ns).to_string())
                );
                let plant_running = procs.iter().any(|q| q.name == "plant" && q.exit.is_none());
                if name == "plant" {
                    procs[i].exit = Some(st);
                    eprintln!("obsloop run: the plant is the loop; stopping the run");
                    terminated_at.get_or_insert(Instant::now());
                    for q in procs.iter().filter(|q| q.exit.is_none()) {
                        send_signal(q.pid, libc::SIGTERM);
                    }
                } else if plan.restart && plant_running && procs[i].restarts < MAX_RESTARTS {
                    let p = &mut procs[i];
                    p.restarts += 1;
                    match spawn(&plan, &p.bin, u64::from(p.restarts), i, &tx) {
                        Ok(new_pid) => {
                            p.pid = new_pid;
                            faults.push(LauncherFault {
                                process: name,
                                kind: FaultKind::Restart,
                                t_ns: clock::now_ns(),
                                detail: format!("pid {new_pid}"),
                            });
                            eprintln!("obsloop run: restarted {name} as pid {new_pid}");
                        }
                        Err(e) => {
                            eprintln!("obsloop run: {e}");
                            p.exit = Some(st);
                        }
                    }
                } else {
                    procs[i].exit = Some(st);
                }
                // The survivors' ports stop counting the dead one only once it is cleaned up;
                // done after the restart (which cleans up too), not to delay it by ~30 ms.
                transport::cleanup_dead_nodes(&config);
            }
        }
        let loop_done = LOOP_PROCESSES
            .iter()
            .all(|n| procs.iter().any(|p| p.name == *n && p.exit.is_some()));
        if loop_done && !optimiser_stopped {
            optimiser_stopped = true;
            if let Some(p) = procs
                .iter()
                .find(|p| p.name == "optimiser" && p.exit.is_none())
            {
                send_signal(p.pid, libc::SIGTERM);
            }
        }
        let now = Instant::now();
        if terminated_at.is_none() && (signal::stop_requested() || now > hard_deadline) {
            if now > hard_deadline {
                eprintln!("obsloop run: the run overran its time limit; stopping every process");
            }
            for p in procs.iter().filter(|p| p.exit.is_none()) {
                send_signal(p.pid, libc::SIGTERM);
            }
            terminated_at = Some(now);
        }
        if let Some(t) = terminated_at
            && now > t + Duration::from_secs(5)
            && !killed
        {
            killed = true;
            for p in procs.iter().filter(|p| p.exit.is_none()) {
                eprintln!("obsloop run: {} ignored SIGTERM; killing it", p.name);
                send_signal(p.pid, libc::SIGKILL);
            }
        }
    }
    transport::cleanup_dead_nodes(&config);
    let processes: Vec<super::summary::ProcessEnd> = procs
        .iter()
        .map(|p| super::summary::ProcessEnd {
            name: p.name,
            pid: p.pid,
            exit_code: p.exit.and_then(|s| s.code()),
            restarts: p.restarts,
        })
        .collect();
    let restarts: BTreeMap<&str, u32> = procs.iter().map(|p| (p.name, p.restarts)).collect();
    let summary = summarise(
        &plan,
        &processes,
        &faults,
        &restarts,
        signal::stop_requested(),
    )?;
    let text = serde_json::to_string_pretty(&summary).unwrap_or_default();
    std::fs::write(plan.out.join("summary.json"), text)
        .map_err(|e| CliError::Failed(format!("write summary.json: {e}")))?;
    transport::remove_run_segments(std::path::Path::new("/dev/shm"), &plan.run_id);
    if let Err(e) = super::summary::merge_time_series(&plan.out) {
        eprintln!("obsloop run: warning: could not write timeseries.csv: {e}");
    }
    Ok(summary)
}
