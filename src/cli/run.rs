//! `obsloop run`: the real-time loop as separate processes over iceoryx2.
//!
//! Starts `obsloop-sensor`, `-ekf`, `-controller`, `-optimiser` and `-plant` (found next to this
//! executable) under one run id, waits for the plant's last tick to pass through the chain,
//! stops the optimiser, then reads each process's telemetry from the run directory and prints
//! the latency table (or `--json`) and writes `summary.json` and `timeseries.csv` there.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime};

use obsloop::scenario::{Scenario, WaitStrategy, validate_rate};
use obsloop::transport;
use serde_json::{Value, json};

use super::CliError;

#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// Built-in scenario name (holonomic, consensus) or path to a scenario TOML.
    #[arg(long, default_value = "holonomic")]
    pub scenario: String,
    /// Run length in seconds (default: the scenario's `runtime.duration_s`, 10 s built in).
    #[arg(long)]
    pub duration: Option<f64>,
    /// Loop rate (default `runtime.rate_hz`, 1 kHz built in).
    #[arg(long)]
    pub rate_hz: Option<f64>,
    /// How downstream stages wait: hybrid (time-triggered, default), event or spin.
    #[arg(long)]
    pub wait: Option<String>,
    /// Names every iceoryx2 service and shared-memory file of the run (default: pid + time).
    #[arg(long)]
    pub run_id: Option<String>,
    /// Print the JSON summary instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Run directory (default `runs/<run-id>`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Pin each process to its layout core (default for hybrid and spin).
    #[arg(long, conflicts_with = "no_pin")]
    pub pin: bool,
    #[arg(long)]
    pub no_pin: bool,
    /// SCHED_FIFO + mlockall for the stages (default for hybrid); falls back with a warning.
    #[arg(long, conflicts_with = "no_rt")]
    pub rt: bool,
    #[arg(long)]
    pub no_rt: bool,
    /// Noise seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Seconds until the optimiser publishes its gains (default: 30 % of the run, at most 0.5 s).
    #[arg(long)]
    pub gain_delay: Option<f64>,
}

impl Args {
    /// The arguments of a bare `obsloop run`, for `obsloop` with no subcommand.
    pub fn defaults() -> Self {
        #[derive(clap::Parser)]
        struct Bare {
            #[command(flatten)]
            args: Args,
        }
        <Bare as clap::Parser>::parse_from(["run"]).args
    }
}

/// The processes of a run, in start order (the plant last: it paces the loop once all are up).
pub const PROCESSES: [&str; 5] = ["sensor", "ekf", "controller", "optimiser", "plant"];
const LOOP_PROCESSES: [&str; 4] = ["plant", "sensor", "ekf", "controller"];
/// Histograms in the summary: (name, process that recorded it).
const HISTOGRAMS: [(&str, &str); 6] = [
    ("wake", "plant"),
    ("sensor", "sensor"),
    ("ekf", "ekf"),
    ("controller", "controller"),
    ("e2e", "plant"),
    ("swap", "controller"),
];

// The services' own SIGINT/SIGTERM flag: the launcher stops the same way they do.
#[path = "../../services/common/signal.rs"]
mod signal;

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

fn signal(child: &Child, sig: libc::c_int) {
    // SAFETY: plain kill(2) on our own child's pid.
    unsafe { libc::kill(child.id() as libc::pid_t, sig) };
}

/// A resolved `run`: what the processes get on their command lines.
#[derive(Debug, Clone)]
pub struct Plan {
    pub scenario: String,
    pub run_id: String,
    pub rate_hz: f64,
    pub duration_s: f64,
    pub wait: WaitStrategy,
    pub out: PathBuf,
    pub pin: bool,
    pub rt: bool,
    pub seed: u64,
    pub gain_delay: Option<f64>,
}

impl Plan {
    pub fn from_args(a: &Args) -> Result<Self, CliError> {
        let sc = Scenario::load(&a.scenario)?;
        let rate_hz = a.rate_hz.unwrap_or(sc.runtime.rate_hz);
        validate_rate("--rate-hz", rate_hz).map_err(|e| CliError::Input(e.to_string()))?;
        let duration_s = a.duration.unwrap_or(sc.runtime.duration_s);
        if !(duration_s.is_finite() && duration_s > 0.0) {
            return Err(CliError::Input(format!(
                "--duration: must be a finite number of seconds > 0, got {duration_s}"
            )));
        }
        if let Some(d) = a.gain_delay
            && !(d.is_finite() && d >= 0.0)
        {
            return Err(CliError::Input(format!(
                "--gain-delay: must be a finite number of seconds >= 0, got {d}"
            )));
        }
        let wait = match &a.wait {
            None => sc.runtime.wait,
            Some(w) => WaitStrategy::parse(w).ok_or_else(|| {
                CliError::Input(format!(
                    "--wait: unknown strategy `{w}`: expected event, spin or hybrid"
                ))
            })?,
        };
        let run_id = a.run_id.clone().unwrap_or_else(|| {
            let ms = SystemTime::now()
                .duration_since(SystemTime::UNIX_EPOCH)
                .unwrap_or_default()
                .as_millis();
            format!("{}-{ms}", std::process::id())
        });
        transport::validate_run_id(&run_id)
            .map_err(|e| CliError::Input(format!("--run-id: {e}")))?;
        let out = a
            .out
            .clone()
            .unwrap_or_else(|| PathBuf::from("runs").join(&run_id));
        std::fs::create_dir_all(&out)
            .map_err(|e| CliError::Failed(format!("cannot create {}: {e}", out.display())))?;
        let out = out.canonicalize().unwrap_or(out);
        Ok(Self {
            scenario: a.scenario.clone(),
            run_id,
            rate_hz,
            duration_s,
            wait,
            out,
            pin: !a.no_pin && (a.pin || wait != WaitStrategy::Event),
            rt: !a.no_rt && (a.rt || wait == WaitStrategy::Hybrid),
            seed: a.seed,
            gain_delay: a.gain_delay,
        })
    }

    fn command_line(&self) -> Vec<String> {
        let mut v = vec![
            "--scenario".into(),
            self.scenario.clone(),
            "--run-id".into(),
            self.run_id.clone(),
            "--rate-hz".into(),
            self.rate_hz.to_string(),
            "--duration".into(),
            self.duration_s.to_string(),
            "--wait".into(),
            self.wait.as_str().into(),
            "--out".into(),
            self.out.display().to_string(),
            "--seed".into(),
            self.seed.to_string(),
        ];
        if self.pin {
            v.push("--pin".into());
        }
        if self.rt {
            v.push("--rt".into());
        }
        if let Some(d) = self.gain_delay {
            v.extend(["--gain-delay".into(), d.to_string()]);
        }
        v
    }
}

/// Where the service binaries are: next to the running executable (or its parent, for test
/// and bench executables under `target/<profile>/deps`).
pub fn service_binary(name: &str) -> Result<PathBuf, CliError> {
    let exe = std::env::current_exe().map_err(|e| CliError::Failed(format!("current_exe: {e}")))?;
    let file = format!("obsloop-{name}{}", std::env::consts::EXE_SUFFIX);
    let dir = exe.parent().unwrap_or(Path::new("."));
    for d in [Some(dir), dir.parent()].into_iter().flatten() {
        let p = d.join(&file);
        if p.is_file() {
            return Ok(p);
        }
    }
    Err(CliError::Failed(format!(
        "{file} not found next to {}: build all binaries (cargo build --release)",
        exe.display()
    )))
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
    let bins: Vec<PathBuf> = PROCESSES
        .iter()
        .map(|n| service_binary(n))
        .collect::<Result<_, _>>()?;
    widen_affinity();
    signal::install();
    let args = plan.command_line();
    let mut children: Vec<(&str, Child)> = Vec::new();
    for (name, bin) in PROCESSES.iter().zip(&bins) {
        match Command::new(bin)
            .args(&args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .spawn()
        {
            Ok(c) => children.push((name, c)),
            Err(e) => {
                for (_, c) in &mut children {
                    signal(c, libc::SIGTERM);
                    let _ = c.wait();
                }
                return Err(CliError::Failed(format!(
                    "cannot start {}: {e}",
                    bin.display()
                )));
            }
        }
    }

    let mut codes: BTreeMap<&str, Option<i32>> = BTreeMap::new();
    let hard_deadline = Instant::now() + Duration::from_secs_f64(plan.duration_s + 45.0);
    let mut terminated_at: Option<Instant> = None;
    let mut optimiser_stopped = false;
    while codes.len() < children.len() {
        for (name, c) in &mut children {
            if !codes.contains_key(name)
                && let Ok(Some(st)) = c.try_wait()
            {
                codes.insert(name, st.code());
            }
        }
        let loop_done = LOOP_PROCESSES.iter().all(|n| codes.contains_key(n));
        if loop_done && !optimiser_stopped {
            if let Some((_, c)) = children.iter().find(|(n, _)| *n == "optimiser") {
                signal(c, libc::SIGTERM);
            }
            optimiser_stopped = true;
        }
        let now = Instant::now();
        if terminated_at.is_none() && (signal::stop_requested() || now > hard_deadline) {
            if now > hard_deadline {
                eprintln!("obsloop run: the run overran its time limit; stopping every process");
            }
            for (name, c) in &children {
                if !codes.contains_key(name) {
                    signal(c, libc::SIGTERM);
                }
            }
            terminated_at = Some(now);
        }
        if let Some(t) = terminated_at
            && now > t + Duration::from_secs(5)
        {
            for (name, c) in &mut children {
                if !codes.contains_key(name) {
                    eprintln!("obsloop run: {name} ignored SIGTERM; killing it");
                    let _ = c.kill();
                }
            }
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let processes: Vec<(String, u32, Option<i32>)> = children
        .iter()
        .map(|(n, c)| (n.to_string(), c.id(), codes[n]))
        .collect();
    let summary = summarise(&plan, &processes, signal::stop_requested())?;
    let text = serde_json::to_string_pretty(&summary).unwrap_or_default();
    std::fs::write(plan.out.join("summary.json"), text)
        .map_err(|e| CliError::Failed(format!("write summary.json: {e}")))?;
    remove_global_segment(&plan.run_id);
    if let Err(e) = merge_time_series(&plan.out) {
        eprintln!("obsloop run: warning: could not write timeseries.csv: {e}");
    }
    Ok(summary)
}

/// iceoryx2 keeps one 16-byte management segment per resource prefix for good; ours names the
/// run, so once every process of the run has exited it is removed rather than left behind.
fn remove_global_segment(run_id: &str) {
    let prefix = transport::resource_prefix(run_id);
    let Ok(dir) = std::fs::read_dir("/dev/shm") else {
        return;
    };
    for e in dir.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.starts_with(&prefix) && name.ends_with(".global_mgmt") {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

fn read_json(dir: &Path, name: &str) -> Value {
    std::fs::read_to_string(dir.join(format!("{name}.json")))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(Value::Null)
}

fn u(v: &Value) -> u64 {
    v.as_u64().unwrap_or(0)
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .map(|a| a.iter().filter_map(Value::as_f64).collect())
        .unwrap_or_default()
}

/// Builds the summary from the processes' telemetry files.
fn summarise(
    plan: &Plan,
    processes: &[(String, u32, Option<i32>)],
    interrupted: bool,
) -> Result<Value, CliError> {
    let t: BTreeMap<&str, Value> = PROCESSES
        .iter()
        .map(|n| (*n, read_json(&plan.out, n)))
        .collect();
    let plant = &t["plant"];
    let mut latency = serde_json::Map::new();
    for (h, p) in HISTOGRAMS {
        let v = t[p]["histograms"][h].clone();
        let v = if v.is_null() {
            json!({"count": 0, "p50": 0.0, "p90": 0.0, "p99": 0.0, "p999": 0.0, "max": 0.0})
        } else {
            v
        };
        latency.insert(h.to_string(), v);
    }
    let lost: u64 = LOOP_PROCESSES.iter().map(|n| u(&t[n]["lost"])).sum();
    let out_of_order: u64 = LOOP_PROCESSES
        .iter()
        .map(|n| u(&t[n]["out_of_order"]))
        .sum();
    let ticks = u(&plant["ticks"]);
    let misses = u(&plant["deadline_misses"]);
    // ‖x̂ − x‖ at the EKF's last estimate, against the plant's state of the same tick.
    let last_seq = t["ekf"]["last_seq"].as_u64();
    let x_hat = floats(&t["ekf"]["x_hat_final"]);
    let estimate_error_final = last_seq.and_then(|s| {
        plant["state_tail"]
            .as_array()?
            .iter()
            .find(|r| r["seq"].as_u64() == Some(s))
            .map(|r| {
                let x = floats(&r["x"]);
                x.iter()
                    .zip(&x_hat)
                    .map(|(a, b)| (a - b).powi(2))
                    .sum::<f64>()
                    .sqrt()
            })
    });
    let procs: Vec<Value> = processes
        .iter()
        .map(|(n, pid, code)| json!({"name": n, "pid": pid, "exit_code": code}))
        .collect();
    Ok(json!({
        "run_id": plan.run_id,
        "scenario": plan.scenario,
        "ticks": ticks,
        "rate_hz": plan.rate_hz,
        "duration_s": plan.duration_s,
        "wait": plan.wait.as_str(),
        "pinned": plan.pin,
        "realtime": plan.rt && t["plant"]["realtime"].as_bool().unwrap_or(false),
        "deadline_misses": misses,
        "deadline_miss_rate": if ticks > 1 { misses as f64 / (ticks - 1) as f64 } else { 0.0 },
        "late_controls": u(&plant["late_controls"]),
        "lost_samples": lost,
        "out_of_order_samples": out_of_order,
        "lost_controls": u(&plant["lost"]),
        "gain_swaps": t["controller"]["gain_swaps"].clone(),
        "gains_rejected": u(&t["controller"]["gains_rejected"]),
        "gain_version_final": u(&plant["gain_version_final"]),
        "gain_version_changes": plant["gain_version_changes"].clone(),
        "latency_us": latency,
        "estimate_error_final": estimate_error_final,
        "estimate_final": x_hat,
        "state_final": plant["state_final"].clone(),
        "processes": procs,
        "interrupted": interrupted,
        "run_dir": plan.out.display().to_string(),
    }))
}

/// `timeseries.csv`: the plant's rows joined with the EKF's on `seq`.
fn merge_time_series(dir: &Path) -> std::io::Result<()> {
    let plant = std::fs::read_to_string(dir.join("plant.csv"))?;
    let ekf = std::fs::read_to_string(dir.join("ekf.csv")).unwrap_or_default();
    let mut est: BTreeMap<&str, &str> = BTreeMap::new();
    let mut ekf_lines = ekf.lines();
    let ekf_header = ekf_lines
        .next()
        .map(|h| h.split_once(',').map_or("", |(_, r)| r))
        .unwrap_or("");
    for l in ekf_lines {
        if let Some((seq, rest)) = l.split_once(',') {
            est.insert(seq, rest);
        }
    }
    let mut out = String::with_capacity(plant.len() * 2);
    let mut lines = plant.lines();
    if let Some(h) = lines.next() {
        out.push_str(h);
        if !ekf_header.is_empty() {
            out.push(',');
            out.push_str(ekf_header);
        }
        out.push('\n');
    }
    let blanks = ",".repeat(ekf_header.split(',').count());
    for l in lines {
        out.push_str(l);
        let seq = l.split_once(',').map_or(l, |(s, _)| s);
        match est.get(seq) {
            Some(r) => {
                out.push(',');
                out.push_str(r);
            }
            None if !ekf_header.is_empty() => out.push_str(&blanks),
            None => {}
        }
        out.push('\n');
    }
    std::fs::write(dir.join("timeseries.csv"), out)
}

/// The human-readable report.
pub fn print_table(s: &Value) {
    let f = |v: &Value| v.as_f64().unwrap_or(0.0);
    println!(
        "obsloop run {}: {}, {} ticks at {} Hz, wait {}{}{}",
        s["run_id"].as_str().unwrap_or(""),
        s["scenario"].as_str().unwrap_or(""),
        u(&s["ticks"]),
        f(&s["rate_hz"]),
        s["wait"].as_str().unwrap_or(""),
        if s["pinned"].as_bool() == Some(true) {
            ", pinned"
        } else {
            ""
        },
        if s["realtime"].as_bool() == Some(true) {
            ", SCHED_FIFO"
        } else {
            ""
        },
    );
    println!(
        "{:<12} {:>8} {:>9} {:>9} {:>9} {:>9} {:>10}",
        "latency µs", "count", "p50", "p90", "p99", "p99.9", "max"
    );
    for (h, _) in HISTOGRAMS {
        let v = &s["latency_us"][h];
        println!(
            "{:<12} {:>8} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>10.1}",
            h,
            u(&v["count"]),
            f(&v["p50"]),
            f(&v["p90"]),
            f(&v["p99"]),
            f(&v["p999"]),
            f(&v["max"])
        );
    }
    println!(
        "deadline misses {} ({:.3} %), lost samples {}, out of order {}",
        u(&s["deadline_misses"]),
        100.0 * f(&s["deadline_miss_rate"]),
        u(&s["lost_samples"]),
        u(&s["out_of_order_samples"])
    );
    let swaps = s["gain_swaps"].as_array().cloned().unwrap_or_default();
    if swaps.is_empty() {
        println!("gain swaps: none");
    }
    for w in swaps {
        println!(
            "gain swap: v{} took effect at tick {} ({:.1} µs after publication)",
            u(&w["version"]),
            u(&w["tick"]),
            f(&w["latency_us"])
        );
    }
    if u(&s["gains_rejected"]) > 0 {
        println!("gain sets rejected: {}", u(&s["gains_rejected"]));
    }
    match s["estimate_error_final"].as_f64() {
        Some(e) => println!("estimate error ‖x̂ − x‖ at the end: {e:.4}"),
        None => println!("estimate error at the end: unavailable"),
    }
    for p in s["processes"].as_array().into_iter().flatten() {
        if p["exit_code"].as_i64() != Some(0) {
            println!(
                "process {} (pid {}) exited with {}",
                p["name"].as_str().unwrap_or(""),
                p["pid"],
                p["exit_code"]
            );
        }
    }
    println!("run directory: {}", s["run_dir"].as_str().unwrap_or(""));
}

pub fn main(args: Args) -> Result<(), CliError> {
    let plan = Plan::from_args(&args)?;
    let summary = launch(&plan)?;
    if args.json {
        super::print_json(&summary);
    } else {
        print_table(&summary);
    }
    let failed: Vec<String> = summary["processes"]
        .as_array()
        .into_iter()
        .flatten()
        .filter(|p| p["exit_code"].as_i64() != Some(0))
        .map(|p| format!("{} ({})", p["name"].as_str().unwrap_or(""), p["exit_code"]))
        .collect();
    if !failed.is_empty() {
        return Err(CliError::Failed(format!(
            "processes failed: {}",
            failed.join(", ")
        )));
    }
    Ok(())
}
