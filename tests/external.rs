//! Outside processes on the published contract: `obsloop schema` against the Rust layouts (the
//! generated C header compiled, the Python module imported), and `obsloop run --external` with
//! the example Python plant and sensor (`examples/python/`, the `iceoryx2==0.10.0` wheel, which
//! `.ci/run` installs: these tests fail, not skip, without it).

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::Mutex;

use obsloop::runtime::contract::{CONTRACT_VERSION, Contract};
use obsloop::runtime::msg::StateMsg;
use obsloop::runtime::ports::{open_topic, publisher};
use obsloop::runtime::topics::Topic;
use serde_json::Value;

use common::{obsloop, out_dir, run_id, shm_entries};

/// Loops run one at a time (they share the two cores).
static SERIAL: Mutex<()> = Mutex::new(());

/// `obsloop schema --run-id ID FORMAT`, with `--run-dir` if given; it must succeed.
fn schema(id: &str, format: &str, run_dir: Option<&Path>) -> String {
    let mut cmd = obsloop();
    cmd.args(["schema", "--run-id", id, format]);
    if let Some(d) = run_dir {
        cmd.arg("--run-dir").arg(d);
    }
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn every_payload_is_described_field_by_field() {
    let c = Contract::of("layout");
    for t in &c.types {
        // repr(C) with explicit padding: the fields tile the struct with no hole.
        let mut end = 0;
        for f in &t.fields {
            assert_eq!(
                f.offset, end,
                "{}.{} is not where the last field ended",
                t.name, f.name
            );
            end = f.offset + f.size;
        }
        assert_eq!(
            end, t.size,
            "{}: fields end at {end} of {} bytes",
            t.name, t.size
        );
        assert!(
            t.type_name.contains(&format!("::v{CONTRACT_VERSION}::")),
            "{}: type name {} does not carry contract v{CONTRACT_VERSION}",
            t.name,
            t.type_name
        );
    }
    for topic in Topic::ALL {
        assert!(
            c.types
                .iter()
                .any(|t| t.type_name == topic.payload_type() && t.name == topic.payload_name()),
            "{topic:?}: payload {} not in the contract",
            topic.payload_type()
        );
    }
    // Every field says what it is, who writes it and (but for a few counters) its rule; every
    // table entry names a field that exists.
    for t in &c.types {
        for f in &t.fields {
            assert!(
                !f.doc.meaning.is_empty() && !f.doc.writer.is_empty(),
                "{}.{} has no meaning or writer in its table",
                t.name,
                f.name
            );
        }
    }
    for (name, table) in obsloop::runtime::contract::doc_tables() {
        let t = c.types.iter().find(|t| t.name == name).unwrap();
        for d in table {
            assert!(
                t.fields.iter().any(|f| f.name == d.field),
                "{name}'s table describes `{}`, which it does not have",
                d.field
            );
        }
    }
    let out = obsloop().args(["schema", "--json"]).output().unwrap();
    assert!(out.status.success());
    let json: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["contract_version"], CONTRACT_VERSION);
    assert_eq!(json["topics"][0]["service_name"], "obsloop/RUN_ID/state");
    assert_eq!(json["config"]["prefix"], "iox2_obsloop.RUN_ID.");
    assert_eq!(json["run"], Value::Null, "no run named");
    let u = &json["types"]
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["name"] == "StateMsg")
        .unwrap()["fields"][2];
    assert_eq!(u["name"], "u_applied");
    assert!(
        u["meaning"].as_str().unwrap().contains("[t_{k−1}, t_k]"),
        "{u}"
    );
    let wake = &json["rules"]["wake"];
    // FUTEX_WAKE without FUTEX_PRIVATE_FLAG: the counter is shared between processes.
    assert_eq!(wake["futex_wake_op"], 1);
    assert_eq!(wake["wake_count"], i32::MAX);
    assert_eq!(wake["size_bytes"], 4);
}

#[test]
fn the_schema_of_a_run_that_was_never_started_is_refused_naming_the_file() {
    let id = run_id("norun");
    let dir = out_dir(&id);
    let out = obsloop()
        .args(["schema", "--json", "--run-id", &id, "--run-dir"])
        .arg(&dir)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    let file = dir.join("run.json");
    assert!(stderr.contains(&file.display().to_string()), "{stderr}");
    assert!(stderr.contains("start the run first"), "{stderr}");
    assert!(out.stdout.is_empty(), "printed a contract for no run");
    let out = obsloop()
        .args(["schema", "--json", "--run-id", "not a/valid id"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(stderr.contains("--run-id"), "{stderr}");
}

#[test]
fn a_layout_change_comes_with_a_new_contract_version() {
    assert_eq!(
        obsloop::runtime::contract::fingerprint(),
        obsloop::runtime::contract::LAYOUT_FINGERPRINT,
        "a payload layout changed: bump CONTRACT_VERSION (and the v{CONTRACT_VERSION} in every \
         type name) and set LAYOUT_FINGERPRINT to the new fingerprint"
    );
}

#[test]
fn the_c_header_compiles_and_its_asserts_hold() {
    let dir = std::env::temp_dir().join(format!("obsloop-c-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("obsloop.h"), schema("c-check", "--c", None)).unwrap();
    // The asserts are checked at compile time; the program checks the header against itself.
    std::fs::write(
        dir.join("check.c"),
        "#include \"obsloop.h\"\n#include <stdio.h>\nint main(void) {\n  \
         printf(\"%zu %zu %zu\\n\", sizeof(obsloop_StateMsg), offsetof(obsloop_GainsMsg, k), \
         sizeof(obsloop_GainStatusMsg));\n  return 0;\n}\n",
    )
    .unwrap();
    let exe = dir.join("check");
    compile(
        Command::new("cc")
            .args(["-std=c11", "-Wall", "-Werror", "-o"])
            .arg(&exe)
            .arg(dir.join("check.c")),
    );
    let out = Command::new(&exe).output().unwrap();
    let expect = format!(
        "{} {} {}\n",
        size_of::<StateMsg>(),
        core::mem::offset_of!(obsloop::runtime::msg::GainsMsg, k),
        size_of::<obsloop::runtime::msg::GainStatusMsg>()
    );
    assert_eq!(String::from_utf8_lossy(&out.stdout), expect);
    // A wrong layout fails to compile: the asserts are live.
    let broken = std::fs::read_to_string(dir.join("obsloop.h"))
        .unwrap()
        .replacen("uint32_t flags;", "uint64_t flags;", 1);
    std::fs::write(dir.join("obsloop.h"), broken).unwrap();
    let cc = Command::new("cc")
        .args(["-std=c11", "-fsyntax-only"])
        .arg(dir.join("check.c"))
        .output()
        .unwrap();
    assert!(!cc.status.success(), "a broken header compiled");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The venv's python3 with the iceoryx2 wheel, set up on first use.
fn python() -> Command {
    common::python::python()
}

#[test]
fn the_python_module_matches_the_rust_layouts() {
    let dir = std::env::temp_dir().join(format!("obsloop-py-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let module = dir.join("obsloop_contract.py");
    std::fs::write(&module, schema("py-check", "--python", None)).unwrap();
    // ctypes' own view of every struct, printed as JSON, against the Rust contract.
    let script = "import ctypes, json, importlib.util, sys\n\
        spec = importlib.util.spec_from_file_location('c', sys.argv[1])\n\
        c = importlib.util.module_from_spec(spec); spec.loader.exec_module(c)\n\
        out = {}\n\
        for name in sys.argv[2:]:\n\
        \x20   t = getattr(c, name)\n\
        \x20   out[name] = {'type_name': t.type_name(), 'size': ctypes.sizeof(t), \
        'align': ctypes.alignment(t), 'offsets': [getattr(t, f[0]).offset for f in t._fields_]}\n\
        print(json.dumps(out))\n";
    let contract = Contract::of("py-check");
    let out = python()
        .arg("-c")
        .arg(script)
        .arg(&module)
        .args(contract.types.iter().map(|t| t.name))
        .output()
        .expect("python3 is needed");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let py: Value = serde_json::from_slice(&out.stdout).unwrap();
    for t in &contract.types {
        let p = &py[t.name];
        assert_eq!(p["type_name"], t.type_name, "{}", t.name);
        assert_eq!(p["size"], t.size, "{}", t.name);
        assert_eq!(p["align"], t.align, "{}", t.name);
        let offsets: Vec<usize> = t.fields.iter().map(|f| f.offset).collect();
        assert_eq!(p["offsets"], serde_json::json!(offsets), "{}", t.name);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_foreign_payload_type_and_a_second_publisher_are_refused_by_name() {
    let id = run_id("refuse");
    let node = obsloop::runtime::node::create(&id, "test").unwrap();
    // Someone created `state` with another payload.
    let name = Topic::State.service_name(&id);
    let _foreign = node
        .service_builder(&name.as_str().try_into().unwrap())
        .publish_subscribe::<u64>()
        .create()
        .unwrap();
    let e = open_topic::<_, StateMsg>(&node, &id, Topic::State)
        .unwrap_err()
        .to_string();
    let size = format!("{} bytes", size_of::<StateMsg>());
    let foreign = format!(
        "holds `{}` (8 bytes, alignment 8)",
        core::any::type_name::<u64>()
    );
    for part in [
        name.as_str(),
        "obsloop::v3::StateMsg",
        &size,
        "contract v3",
        &foreign,
    ] {
        assert!(e.contains(part), "`{part}` missing from: {e}");
    }
    drop(_foreign);
    let f = open_topic::<_, obsloop::runtime::msg::ControlMsg>(&node, &id, Topic::Control).unwrap();
    let _first = publisher(&f, &id, Topic::Control).unwrap();
    let e = publisher(&f, &id, Topic::Control).unwrap_err().to_string();
    assert!(e.contains("already has its 1 publisher"), "{e}");
    assert!(e.contains(&Topic::Control.service_name(&id)), "{e}");
}

/// When obsloop opened the topic first, the outside side's error names both payloads too.
#[test]
fn a_foreign_payload_opened_after_obsloop_is_refused_naming_both_sides() {
    let id = run_id("refuse-py");
    let node = obsloop::runtime::node::create(&id, "test").unwrap();
    let _ours = open_topic::<_, StateMsg>(&node, &id, Topic::State).unwrap();
    let dir = std::env::temp_dir().join(format!("obsloop-{id}"));
    std::fs::create_dir_all(&dir).unwrap();
    let module = dir.join("obsloop_contract.py");
    std::fs::write(&module, schema(&id, "--python", None)).unwrap();
    // The outside author's payload: the contract's name, another layout.
    let script = "import ctypes, importlib.util, sys, iceoryx2 as iox2\n\
        spec = importlib.util.spec_from_file_location('c', sys.argv[1])\n\
        c = importlib.util.module_from_spec(spec); spec.loader.exec_module(c)\n\
        class Old(ctypes.Structure):\n\
        \x20   _fields_ = [('seq', ctypes.c_uint32)]\n\
        \x20   @staticmethod\n\
        \x20   def type_name(): return 'mine::OldState'\n\
        c.TOPICS['state']['payload'] = Old\n\
        try:\n\
        \x20   c.open_topic(iox2, c.node(iox2, 'outside'), 'state')\n\
        except c.PayloadMismatch as e:\n\
        \x20   print(e); sys.exit(3)\n";
    let out = python()
        .arg("-c")
        .arg(script)
        .arg(&module)
        .output()
        .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(
        out.status.code(),
        Some(3),
        "no PayloadMismatch: {text}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let held = format!(
        "holds `{}` ({} bytes, alignment {})",
        obsloop::runtime::msg::type_name::<StateMsg>(),
        size_of::<StateMsg>(),
        align_of::<StateMsg>()
    );
    let service = Topic::State.service_name(&id);
    for part in [
        service.as_str(),
        &held,
        "`mine::OldState` (4 bytes, alignment 4",
    ] {
        assert!(text.contains(part), "`{part}` missing from: {text}");
    }
}

/// The example processes, with the contract module generated for run `id`.
struct Examples {
    dir: PathBuf,
}

impl Examples {
    fn new(id: &str) -> Self {
        let dir = std::env::temp_dir().join(format!("obsloop-ex-{id}"));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(
            dir.join("obsloop_contract.py"),
            schema(id, "--python", None),
        )
        .unwrap();
        Self { dir }
    }

    fn start(&self, script: &str, run_dir: &Path) -> Child {
        self.start_with(script, run_dir, &[])
    }

    fn start_with(&self, script: &str, run_dir: &Path, extra: &[&str]) -> Child {
        let examples = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/python");
        python()
            .arg(examples.join(script))
            .arg("--contract")
            .arg(self.dir.join("obsloop_contract.py"))
            .arg("--run-dir")
            .arg(run_dir)
            .args(extra)
            .current_dir(&examples)
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap()
    }
}

impl Drop for Examples {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

fn run_external(id: &str, dir: &Path, roles: &str, extra: &[&str]) -> Child {
    obsloop()
        .args([
            "run",
            "--rate-hz",
            "200",
            "--json",
            "--run-id",
            id,
            "--external",
            roles,
        ])
        .args(extra)
        .arg("--out")
        .arg(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

fn finish(child: Child, what: &str) -> Output {
    let out = child.wait_with_output().unwrap();
    eprintln!("{what} stderr:\n{}", String::from_utf8_lossy(&out.stderr));
    out
}

fn summary(dir: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

/// Every obsloop process exited 0, the estimate converged, the e2e histogram is full, and no
/// shared memory is left.
fn check_loop(s: &Value, id: &str, started: usize) {
    let procs = s["processes"].as_array().unwrap();
    assert_eq!(procs.len(), started, "{procs:?}");
    for p in procs {
        assert_eq!(p["exit_code"], 0, "{p}");
    }
    let ticks = s["ticks"].as_u64().unwrap();
    assert_eq!(ticks, 400, "the external plant's ticks: {s}");
    // Every control is in the e2e histogram; an estimate that a host stall made stale is
    // dropped by the controller (its safe action) and counted instead.
    let e2e = s["latency_us"]["e2e"]["count"].as_u64().unwrap();
    let stale = s["stale_estimates"].as_u64().unwrap();
    assert_eq!(e2e + stale, ticks, "{}", s["latency_us"]);
    assert!(e2e > ticks / 2, "{e2e} controls of {ticks} ticks");
    let err = s["estimate_error_final"].as_f64().expect("estimate error");
    let x0 = 32f64.sqrt();
    assert!(
        err < 0.05 * x0,
        "estimate did not converge: ‖x̂ − x‖ = {err}"
    );
    let left = shm_entries(id);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}

/// A 2 s loop at 200 Hz with `roles` external, run by the example `scripts` (each with its
/// extra arguments): every process succeeds. Returns the run id, its directory and summary.
fn run_with_python(
    tag: &str,
    roles: &str,
    scripts: &[(&str, &[&str])],
    extra: &[&str],
) -> (String, PathBuf, Value) {
    let id = run_id(tag);
    let dir = out_dir(&id);
    let ex = Examples::new(&id);
    let args: Vec<&str> = ["--duration", "2"].iter().chain(extra).copied().collect();
    let run = run_external(&id, &dir, roles, &args);
    let children: Vec<(&str, Child)> = scripts
        .iter()
        .map(|(script, a)| (*script, ex.start_with(script, &dir, a)))
        .collect();
    for (script, child) in children {
        assert!(finish(child, script).status.success(), "{script} failed");
    }
    assert!(
        finish(run, "obsloop run").status.success(),
        "obsloop run failed"
    );
    let s = summary(&dir);
    (id, dir, s)
}

#[test]
fn a_python_plant_runs_the_loop() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (id, _, s) = run_with_python("pyplant", "plant", &[("plant.py", &[])], &[]);
    assert_eq!(s["external"], serde_json::json!(["plant"]));
    check_loop(&s, &id, 4);
    assert_eq!(s["lost_by_hop"]["controller->plant"], Value::Null);
    assert_eq!(s["lost_by_hop"]["sensor->ekf"], 0);
}

#[test]
fn a_recorded_run_with_a_python_plant_replays_bit_for_bit() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (_, dir, s) = run_with_python("pyrec", "plant", &[("plant.py", &[])], &["--record"]);
    // The plant waited for the recorder too: every state is in the recording.
    assert_eq!(s["record"]["samples"]["state"], 400, "{}", s["record"]);
    let replay = obsloop().arg("replay").arg(&dir).output().unwrap();
    let text = String::from_utf8_lossy(&replay.stdout);
    assert!(
        replay.status.success(),
        "{text}{}",
        String::from_utf8_lossy(&replay.stderr)
    );
    assert!(text.contains("0 divergences"), "{text}");
}

#[test]
fn a_python_plant_and_sensor_run_the_loop() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let scripts: [(&str, &[&str]); 2] = [("sensor.py", &[]), ("plant.py", &[])];
    let (id, _, s) = run_with_python("pyboth", "plant,sensor", &scripts, &[]);
    check_loop(&s, &id, 3);
    assert_eq!(s["lost_by_hop"]["ekf->controller"], 0);
}

#[test]
fn non_finite_readings_from_outside_never_reach_the_actuator() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let corrupt: &[&str] = &["--corrupt-every", "40"];
    let (_, dir, s) = run_with_python("pynan", "sensor", &[("sensor.py", corrupt)], &[]);
    // Every 40th reading of 400 is NaN: the EKF skips exactly those updates.
    assert_eq!(s["ekf_skipped_updates"], 10, "{s}");
    let (h, rows) = common::csv(&dir);
    let (u0, u1) = (common::col(&h, "u0"), common::col(&h, "u1"));
    assert!(rows.len() > 100);
    for r in &rows {
        assert!(
            r[u0].is_finite() && r[u1].is_finite(),
            "a control is not finite: {r:?}"
        );
    }
    let err = s["estimate_error_final"].as_f64().unwrap();
    assert!(
        err < 0.05 * 32f64.sqrt(),
        "estimate did not converge: {err}"
    );
}

#[test]
fn a_killed_external_plant_is_reported_and_the_run_ends_cleanly() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("pykill");
    let dir = out_dir(&id);
    let ex = Examples::new(&id);
    let run = run_external(&id, &dir, "plant", &["--duration", "20"]);
    let mut plant = ex.start("plant.py", &dir);
    // Kill it once the loop is under way (the EKF has reported being ready and states flow).
    let t0 = std::time::Instant::now();
    while !dir.join("ekf.ready").exists() && t0.elapsed().as_secs() < 30 {
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::thread::sleep(std::time::Duration::from_secs(1));
    plant.kill().unwrap();
    let _ = plant.wait();
    let out = finish(run, "obsloop run");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a run whose plant died exited 0");
    assert!(stderr.contains("external plant is gone"), "{stderr}");
    assert!(stderr.contains("cannot restart it"), "{stderr}");
    let s = summary(&dir);
    for p in s["processes"].as_array().unwrap() {
        assert_eq!(p["exit_code"], 0, "{p}");
    }
    let faults = s["faults"].as_array().unwrap();
    assert!(
        faults
            .iter()
            .any(|f| f["process"] == "plant" && f["kind"] == "death"),
        "{faults:?}"
    );
    let ticks = s["ticks"].as_u64().unwrap();
    assert!(ticks > 0 && ticks < 4000, "ticks {ticks}");
    let left = shm_entries(&id);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}

#[test]
fn a_bad_external_role_is_refused_by_name() {
    let out = obsloop()
        .args(["run", "--external", "plant,optimiser", "--duration", "1"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("--external[1]: `optimiser` is not a loop stage"),
        "{stderr}"
    );
}

#[test]
fn an_external_plant_that_never_connects_times_out_cleanly() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("pynone");
    let dir = out_dir(&id);
    let run = run_external(
        &id,
        &dir,
        "plant",
        &["--duration", "2", "--connect-timeout", "1"],
    );
    let out = finish(run, "obsloop run");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("did not connect within 1 s"), "{stderr}");
    assert!(stderr.contains(&Topic::State.service_name(&id)), "{stderr}");
    // What an outside side with another payload type would have been refused against.
    let held = format!(
        "which holds `obsloop::v3::StateMsg` ({} bytes, alignment 8)",
        size_of::<StateMsg>()
    );
    assert!(stderr.contains(&held), "{stderr}");
    let left = shm_entries(&id);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}

#[test]
fn the_launcher_creates_the_wake_file_between_two_outside_stages() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let id = run_id("wakes");
    let dir = out_dir(&id);
    let extra = [
        "--wait",
        "event",
        "--duration",
        "1",
        "--connect-timeout",
        "2",
    ];
    let mut run = run_external(&id, &dir, "plant,sensor", &extra);
    // While the launcher waits for the outside plant and sensor, before it gives up.
    let wakes = Topic::LOOP.map(|t| obsloop::runtime::wake::path(&id, t));
    let mut seen = [false; 4];
    while run.try_wait().unwrap().is_none() && !seen.iter().all(|&s| s) {
        for (s, w) in seen.iter_mut().zip(&wakes) {
            *s |= w.exists();
        }
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let out = finish(run, "obsloop run");
    assert_eq!(seen, [true; 4], "wake files {wakes:?}");
    assert_eq!(out.status.code(), Some(1), "nobody connected");
    let left = shm_entries(&id);
    assert!(left.is_empty(), "shared memory left behind: {left:?}");
}

/// `tests/outside/from_schema.py ROLE`, an outside stage written from `obsloop schema --json`
/// alone, for run `id` in `dir`.
fn from_schema(role: &str, id: &str, dir: &Path, extra: &[&str]) -> Child {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/outside/from_schema.py");
    python()
        .arg(script)
        .args([role, env!("CARGO_BIN_EXE_obsloop"), id])
        .arg(dir)
        .args(extra)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap()
}

/// A 2 s loop at 200 Hz with `roles` run by `from_schema.py` (each with `script_args`).
/// Returns the run id, the launcher's output and the summary.
fn run_from_schema(tag: &str, roles: &str, script_args: &[&str]) -> (String, Output, Value) {
    let id = run_id(tag);
    let dir = out_dir(&id);
    let run = run_external(&id, &dir, roles, &["--duration", "2"]);
    let children: Vec<(&str, Child)> = roles
        .split(',')
        .map(|r| (r, from_schema(r, &id, &dir, script_args)))
        .collect();
    for (role, child) in children {
        assert!(
            finish(child, role).status.success(),
            "the outside {role} failed"
        );
    }
    let out = finish(run, "obsloop run");
    let s = summary(&dir);
    (id, out, s)
}

#[test]
fn a_plant_written_from_the_schema_alone_runs_the_loop() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (id, out, s) = run_from_schema("schemaplant", "plant", &[]);
    assert!(out.status.success(), "obsloop run failed: {}", s["reasons"]);
    assert_eq!(s["wait"], "event");
    check_loop(&s, &id, 4);
    // The plant bumped `state`'s wake counter once per state, as the sensor saw.
    assert_eq!(
        s["sequence"]["state"]["wake_bumps"], 400,
        "{}",
        s["sequence"]
    );
}

#[test]
fn a_plant_and_sensor_written_from_the_schema_alone_run_the_loop() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (id, out, s) = run_from_schema("schemaboth", "plant,sensor", &[]);
    assert!(out.status.success(), "obsloop run failed: {}", s["reasons"]);
    check_loop(&s, &id, 3);
    assert_eq!(
        s["sequence"]["measurement"]["wake_bumps"], 400,
        "{}",
        s["sequence"]
    );
    // The outside sensor counts nothing, so its hop's loss is unknown; the EKF's is counted.
    assert_eq!(s["lost_by_hop"]["sensor->ekf"], Value::Null);
    assert_eq!(s["lost_by_hop"]["ekf->controller"], 0);
}

/// The silent failure of issue 27: samples sent, the wake counter never bumped.
#[test]
fn an_outside_plant_that_never_bumps_the_wake_counter_fails_the_run_naming_it() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let (id, out, s) = run_from_schema("nobump", "plant", &["--no-bump"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert_eq!(s["verdict"], "failed");
    let wake = obsloop::runtime::wake::path(&id, Topic::State);
    let reason = s["reasons"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|r| r["reason"].as_str())
        .find(|r| r.starts_with("state:"))
        .unwrap_or_else(|| panic!("no reason names `state`: {}", s["reasons"]));
    for part in [
        "the sensor received 400 samples",
        "bumped the topic's wake counter",
        &wake.display().to_string(),
        " 0 times",
    ] {
        assert!(reason.contains(part), "`{part}` missing from: {reason}");
    }
    assert_eq!(s["sequence"]["state"]["wake_bumps"], 0);
}

/// `libobsloop_c.a` (c/), built into this workspace's target/ (at once when up to date).
fn c_library() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(["build", "--release", "-p", "obsloop-c"])
        .current_dir(root)
        .output()
        .expect("cargo: cannot start");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "building obsloop-c failed:\n{stderr}");
    let lib = root.join("target/release/libobsloop_c.a");
    assert!(lib.exists(), "{} missing after the build", lib.display());
    lib
}

/// `examples/c/plant.c` compiled against run `id`'s header (its parameters included) and
/// `lib`, in `dir`; the header waits for the launcher's run.json.
fn c_plant(lib: &Path, id: &str, dir: &Path) -> PathBuf {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    while !dir.join("run.json").exists() {
        assert!(
            std::time::Instant::now() < deadline,
            "no run.json in {}",
            dir.display()
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    std::fs::write(dir.join("obsloop_contract.h"), schema(id, "--c", Some(dir))).unwrap();
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let exe = dir.join("plant");
    compile(
        Command::new("cc")
            .args(["-O2", "-Wall", "-Wextra", "-Werror", "-I"])
            .arg(dir)
            .arg("-I")
            .arg(root.join("c/include"))
            .arg(root.join("examples/c/plant.c"))
            .arg(lib)
            .args(["-lpthread", "-ldl", "-lm", "-o"])
            .arg(&exe),
    );
    exe
}

/// Runs the C compiler command `cc`; it must succeed (its errors shown if not).
fn compile(cc: &mut Command) {
    let out = cc.output().expect("cc (the C compiler) is needed");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_c_plant_runs_the_loop() {
    let _g = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    // Built before the run starts: a first build takes longer than the launcher waits.
    let lib = c_library();
    let id = run_id("cplant");
    let dir = out_dir(&id);
    let run = run_external(&id, &dir, "plant", &["--duration", "2"]);
    let exe = c_plant(&lib, &id, &dir);
    let plant = Command::new(exe)
        .arg(&id)
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    assert!(
        finish(plant, "C plant").status.success(),
        "the C plant failed"
    );
    let out = finish(run, "obsloop run");
    let s = summary(&dir);
    assert!(out.status.success(), "obsloop run failed: {}", s["reasons"]);
    assert_eq!(s["external"], serde_json::json!(["plant"]));
    check_loop(&s, &id, 4);
    assert_eq!(
        s["sequence"]["state"]["wake_bumps"], 400,
        "{}",
        s["sequence"]
    );
}
