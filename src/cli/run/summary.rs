//! The run's summary: every process's telemetry file (`<name>.json`, written at its exit) and
//! the launcher's own fault records merged into one JSON object, the table printed from it, and
//! the joined time series.

use std::collections::BTreeMap;
use std::path::Path;

use obsloop::fault::{FaultKind, TickClock};
use serde_json::{Value, json};

use super::{CliError, HISTOGRAMS, LOOP_PROCESSES, PROCESSES, Plan};

/// A fault the launcher saw itself (a death, a restart).
#[derive(Debug, Clone)]
pub struct LauncherFault {
    pub process: &'static str,
    pub kind: FaultKind,
    pub t_ns: u64,
    pub detail: String,
}

/// How the last instance of a process ended.
#[derive(Debug, Clone)]
pub struct ProcessEnd {
    pub name: &'static str,
    pub pid: u32,
    /// `None` when killed by a signal.
    pub exit_code: Option<i32>,
    pub restarts: u32,
}

/// Faults listed in the table (all are in summary.json).
const MAX_FAULT_LINES: usize = 20;

/// The data path's hops as (sender, receiver): what one publishes the next receives.
const HOPS: [(&str, &str); 4] = [
    ("plant", "sensor"),
    ("sensor", "ekf"),
    ("ekf", "controller"),
    ("controller", "plant"),
];

fn read_json(dir: &Path, name: &str) -> Value {
    std::fs::read_to_string(dir.join(format!("{name}.json")))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(Value::Null)
}

/// The lines of `<dir>/<name>.ready`, one per started instance.
pub fn ready_lines(dir: &Path, name: &str) -> Vec<Value> {
    std::fs::read_to_string(dir.join(format!("{name}.ready")))
        .unwrap_or_default()
        .lines()
        .filter_map(|l| serde_json::from_str(l).ok())
        .collect()
}

/// The plant's tick grid, from the first line of its ready file (written before tick 0).
pub fn plant_clock(dir: &Path) -> Option<TickClock> {
    let first = ready_lines(dir, "plant").into_iter().next()?;
    Some(TickClock {
        t0_ns: first["t0_ns"].as_u64()?,
        period_ns: first["period_ns"].as_u64().filter(|&p| p > 0)?,
    })
}

/// Removes what an earlier run left in the same directory (telemetry, ready files), so this
/// run's summary is built from this run's processes only.
pub fn clear_previous(dir: &Path) {
    for n in PROCESSES {
        for ext in ["json", "ready", "hlog", "csv"] {
            let _ = std::fs::remove_file(dir.join(format!("{n}.{ext}")));
        }
    }
}

fn u(v: &Value) -> u64 {
    v.as_u64().unwrap_or(0)
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .map(|a| a.iter().filter_map(Value::as_f64).collect())
        .unwrap_or_default()
}

/// Every fault of the run, sorted by time: the launcher's and each process's own.
fn all_faults(
    t: &BTreeMap<&str, Value>,
    launcher: &[LauncherFault],
    tick_of: &dyn Fn(u64) -> Option<u64>,
) -> Vec<Value> {
    let mut v: Vec<(u64, Value)> = launcher
        .iter()
        .map(|f| {
            (
                f.t_ns,
                json!({"process": f.process, "kind": f.kind.as_str(), "tick": tick_of(f.t_ns), "t_ns": f.t_ns, "detail": f.detail}),
            )
        })
        .collect();
    for (name, tel) in t {
        for f in tel["faults"].as_array().into_iter().flatten() {
            let t_ns = u(&f["t_ns"]);
            let mut f = f.clone();
            f["process"] = json!(name);
            v.push((t_ns, f));
        }
    }
    v.sort_by_key(|(t, _)| *t);
    v.into_iter().map(|(_, f)| f).collect()
}

/// For each restart of a loop process: its new instance's ready time, and the first plant
/// recovery (fresh control again) after that.
fn recoveries(
    dir: &Path,
    launcher: &[LauncherFault],
    plant_faults: &[Value],
    tick_of: &dyn Fn(u64) -> Option<u64>,
) -> Vec<Value> {
    let mut out = Vec::new();
    for f in launcher.iter().filter(|f| f.kind == FaultKind::Restart) {
        if !LOOP_PROCESSES.contains(&f.process) {
            continue;
        }
        let pid = f.detail.trim_start_matches("pid ").parse::<u64>().ok();
        let ready = ready_lines(dir, f.process)
            .into_iter()
            .find(|l| l["pid"].as_u64() == pid)
            .and_then(|l| l["t_ns"].as_u64());
        let resumed = plant_faults
            .iter()
            .filter(|p| p["kind"] == "recovery")
            .filter_map(|p| p["t_ns"].as_u64())
            .find(|&t| t >= ready.unwrap_or(f.t_ns));
        out.push(json!({
            "process": f.process,
            "ready_tick": ready.and_then(tick_of),
            "resumed_tick": resumed.and_then(tick_of),
            "resume_ms": ready.zip(resumed).map(|(r, s)| s.saturating_sub(r) as f64 * 1e-6),
        }));
    }
    out
}

/// Builds the summary from the processes' telemetry files and the launcher's records.
pub fn summarise(
    plan: &Plan,
    processes: &[ProcessEnd],
    launcher_faults: &[LauncherFault],
    restarts: &BTreeMap<&str, u32>,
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
    // A hop's loss is only known when neither end died: a killed instance reports nothing.
    let died = |n: &str| launcher_faults.iter().any(|f| f.process == n);
    let mut lost_by_hop = serde_json::Map::new();
    for (from, to) in HOPS {
        let v = if died(from) || died(to) || t[from].is_null() || t[to].is_null() {
            Value::Null
        } else {
            json!(u(&t[from]["published"]).saturating_sub(u(&t[to]["received"])))
        };
        lost_by_hop.insert(format!("{from}->{to}"), v);
    }
    let lost: u64 = lost_by_hop.values().filter_map(Value::as_u64).sum();
    let lost_controls = lost_by_hop["controller->plant"].clone();
    let out_of_order: u64 = LOOP_PROCESSES
        .iter()
        .map(|n| u(&t[n]["out_of_order"]))
        .sum();
    let ticks = u(&plant["ticks"]);
    let misses = u(&plant["deadline_misses"]);
    let clock = plant_clock(&plan.out);
    let tick_of = move |t_ns: u64| clock.map(|c| c.tick_at(t_ns));
    let faults = all_faults(&t, launcher_faults, &tick_of);
    let plant_faults: Vec<Value> = plant["faults"].as_array().cloned().unwrap_or_default();
    let recoveries = recoveries(&plan.out, launcher_faults, &plant_faults, &tick_of);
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
        .map(|p| json!({"name": p.name, "pid": p.pid, "exit_code": p.exit_code, "restarts": p.restarts}))
        .collect();
    let memory: Vec<Value> = PROCESSES
        .iter()
        .filter(|n| !t[*n].is_null())
        .map(|n| json!({"name": n, "rss_start_kib": t[*n]["rss_start_kib"], "rss_end_kib": t[*n]["rss_end_kib"]}))
        .collect();
    let rejected = u(&t["controller"]["gains_rejected"]);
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
        "lost_by_hop": lost_by_hop,
        "out_of_order_samples": out_of_order,
        "lost_controls": lost_controls,
        "zero_input_ticks": u(&plant["zero_input_ticks"]),
        "stale_estimates": u(&t["controller"]["stale_estimates"]),
        "gain_swaps": t["controller"]["gain_swaps"].clone(),
        "gains_rejected": rejected,
        "invalid_gains_rejected": rejected,
        "gain_version_final": u(&plant["gain_version_final"]),
        "gain_version_changes": plant["gain_version_changes"].clone(),
        "latency_us": latency,
        "estimate_error_final": estimate_error_final,
        "estimate_final": x_hat,
        "state_final": plant["state_final"].clone(),
        "faults": faults,
        "restarts": restarts,
        "recoveries": recoveries,
        "memory": memory,
        "processes": procs,
        "interrupted": interrupted,
        "run_dir": plan.out.display().to_string(),
    }))
}

/// `timeseries.csv`: the plant's rows joined with the EKF's on `seq`.
pub(super) fn merge_time_series(dir: &Path) -> std::io::Result<()> {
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
    let faults = s["faults"].as_array().cloned().unwrap_or_default();
    if !faults.is_empty() {
        println!("faults: {}", faults.len());
    }
    for f in faults.iter().take(MAX_FAULT_LINES) {
        println!(
            "  tick {:>7}  {:<10} {:<11} {}",
            f["tick"].as_u64().map_or("-".into(), |t| t.to_string()),
            f["process"].as_str().unwrap_or(""),
            f["kind"].as_str().unwrap_or(""),
            f["detail"].as_str().unwrap_or("")
        );
    }
    if faults.len() > MAX_FAULT_LINES {
        println!(
            "  ... {} more in summary.json",
            faults.len() - MAX_FAULT_LINES
        );
    }
    if u(&s["zero_input_ticks"]) > 0 {
        println!(
            "plant held zero input for {} ticks (stale control)",
            u(&s["zero_input_ticks"])
        );
    }
    for r in s["recoveries"].as_array().into_iter().flatten() {
        match r["resume_ms"].as_f64() {
            Some(ms) => println!(
                "{} restarted: loop resumed {ms:.1} ms after it was ready",
                r["process"].as_str().unwrap_or("")
            ),
            None => println!(
                "{} restarted: the loop did not resume before the end",
                r["process"].as_str().unwrap_or("")
            ),
        }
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
    let mem: Vec<String> = s["memory"]
        .as_array()
        .into_iter()
        .flatten()
        .map(|m| {
            format!(
                "{} {}→{}",
                m["name"].as_str().unwrap_or(""),
                u(&m["rss_start_kib"]),
                u(&m["rss_end_kib"])
            )
        })
        .collect();
    if !mem.is_empty() {
        println!("resident memory KiB (loop start→end): {}", mem.join(", "));
    }
    println!("run directory: {}", s["run_dir"].as_str().unwrap_or(""));
}
