//! Loop stages run by outside processes (`--external`): what the launcher tells their authors,
//! how it waits for them to connect, and how it watches them while the loop runs.
//!
//! A stage is *present* once a publisher is on its output topic. The launcher subscribes to each
//! external role's output: a role whose publisher vanishes (dead-node clean-up removes a killed
//! process's ports) before its last tick went out has died, and a dead plant ends the run, as
//! the built-in plant's death does; one that leaves after its last tick has simply finished. An
//! external plant's tick grid and last states (for the final estimate error) come from what it
//! published.

use obsloop::runtime::StageTopics;
use std::path::Path;
use std::time::Duration;

use iceoryx2::node::Node;
use iceoryx2::prelude::PortFactory;
use obsloop::fault::FaultKind;
use obsloop::runtime::message::Stamped;
use obsloop::runtime::msg::{ControlMsg, EstimateMsg, MeasurementMsg, StateMsg};
use obsloop::runtime::poll::poll_for;
use obsloop::runtime::ports::{Input, held_payload, open_topic};
use obsloop::runtime::report::{Detail, PlantReport, ProcessReport, Ready, StateAt};
use obsloop::runtime::run_dir::RunDir;
use obsloop::runtime::telemetry::append_ready;
use obsloop::runtime::topics::Topic;
use obsloop::runtime::{Ipc, Process, clock, contract::CONTRACT_VERSION, node, signal};

use super::{CliError, Plan};

/// States kept for the final estimate-error comparison (as the built-in plant keeps).
const TAIL: usize = 64;

/// What was published on a topic since the last look.
#[derive(Debug, Clone, Copy, Default)]
struct Drained {
    any: bool,
    /// The last tick was among it.
    last: bool,
}

/// One external role's output topic (and its input), as the launcher watches it.
struct Output {
    /// How many publishers it has.
    publishers: Box<dyn Fn() -> usize>,
    /// The processes that hold them.
    publisher_pids: Box<dyn Fn() -> Vec<i32>>,
    /// Drains what was published since the last call. (The plant's states are taken by
    /// [`ExternalWatch::take_states`] instead.)
    drain: Box<dyn FnMut() -> Drained>,
    /// Drains the role's input: whether anything arrived (always, for the plant, a source).
    fed: Box<dyn FnMut() -> bool>,
}

/// A subscriber's drain, or nothing to drain.
fn drainer<T: Stamped>(sub: Option<Input<T>>) -> impl FnMut() -> Drained {
    move || {
        let mut d = Drained::default();
        if let Some(sub) = &sub {
            // A receive error ends the drain as an empty queue would: the next poll retries.
            let _ = sub.drain(|m| {
                d.any = true;
                d.last |= m.header().is_last();
            });
        }
        d
    }
}

fn output<T: Stamped, I: Stamped>(
    node: &Node<Ipc>,
    run_id: &str,
    topic: Topic,
    input: Option<Topic>,
) -> Result<Output, CliError> {
    let f = std::rc::Rc::new(open_topic::<_, T>(node, run_id, topic)?);
    let sub = (topic != Topic::State)
        .then(|| Input::subscribe(&f, topic.as_str()))
        .transpose()?;
    let fed = input
        .map(|t| Input::<I>::open(node, run_id, t, t.as_str()))
        .transpose()?;
    let mut fed_drain = drainer(fed);
    let pids = f.clone();
    Ok(Output {
        publishers: Box::new(move || f.dynamic_config().number_of_publishers()),
        publisher_pids: Box::new(move || {
            let mut v = Vec::new();
            pids.dynamic_config().list_publishers(|d| {
                if let Ok(pid) = d.node_id.pid::<Ipc>() {
                    v.push(pid.value());
                }
                iceoryx2::prelude::CallbackProgression::Continue
            });
            v
        }),
        drain: Box::new(drainer(sub)),
        fed: Box::new(move || input.is_none() || fed_drain().any),
    })
}

/// The watch on `role`'s output topic and input.
fn output_of(node: &Node<Ipc>, run_id: &str, role: Process) -> Result<Output, CliError> {
    use Topic as T;
    match role {
        Process::Plant => output::<StateMsg, ControlMsg>(node, run_id, T::State, None),
        Process::Sensor => {
            output::<MeasurementMsg, StateMsg>(node, run_id, T::Measurement, Some(T::State))
        }
        Process::Ekf => {
            output::<EstimateMsg, MeasurementMsg>(node, run_id, T::Estimate, Some(T::Measurement))
        }
        Process::Controller => {
            output::<ControlMsg, EstimateMsg>(node, run_id, T::Control, Some(T::Estimate))
        }
        Process::Optimiser | Process::Recorder => Err(CliError::Input(format!(
            "--external: the {role} is not a loop stage"
        ))),
    }
}

/// Tells the user what each external role must do (on stderr: stdout carries the summary).
pub fn announce(plan: &Plan) {
    let run_id = &plan.s.run_id;
    for role in &plan.external {
        eprintln!(
            "obsloop run: waiting up to {} s for the external {role} (run id {run_id}, contract v{CONTRACT_VERSION}, wait {})",
            plan.s.connect_timeout_s,
            plan.s.wait.as_str()
        );
        for (what, topic) in [("publish", role.output()), ("subscribe", role.input())] {
            if let Some(t) = topic {
                eprintln!(
                    "  {what:<9} {}  ({})",
                    t.service_name(run_id),
                    t.payload_type()
                );
            }
        }
    }
    eprintln!(
        "  contract: obsloop schema --run-id {run_id} --python   (or --c, --json); run: {}",
        RunDir::new(&plan.s.out).config().display()
    );
}

/// One external role: its output, whether it has published, whether its last tick went out.
struct Role {
    role: Process,
    out: Output,
    seen: bool,
    finished: bool,
    /// When the launcher last found something it published.
    last_out_ns: Option<u64>,
    /// Found silent (reported once; its end is then no death of its own).
    silent: bool,
}

impl Role {
    /// Silent: it has published, is not done, its publisher lives, and nothing came for more
    /// than `after_ns` while its input kept coming (a source's always does).
    fn silent_now(&self, now_ns: u64, fed: bool, after_ns: u64) -> bool {
        !self.silent
            && !self.finished
            && fed
            && self
                .last_out_ns
                .is_some_and(|t| now_ns.saturating_sub(t) > after_ns)
    }
}

/// The launcher's view of the external roles.
pub struct ExternalWatch {
    _node: Node<Ipc>,
    roles: Vec<Role>,
    /// `stale_after` periods: a role silent for longer is `silent`.
    silent_after_ns: u64,
    state: Option<Input<StateMsg>>,
    first: Option<StateMsg>,
    tail: Vec<StateAt>,
    last: Option<StateMsg>,
}

impl ExternalWatch {
    pub fn open(plan: &Plan) -> Result<Self, CliError> {
        let run_id = &plan.s.run_id;
        let node = node::create(run_id, "launcher")?;
        let roles = plan
            .external
            .iter()
            .map(|&role| {
                Ok(Role {
                    role,
                    out: output_of(&node, run_id, role)?,
                    seen: false,
                    finished: false,
                    last_out_ns: None,
                    silent: false,
                })
            })
            .collect::<Result<_, CliError>>()?;
        let state = if plan.external.contains(&Process::Plant) {
            Some(Input::open(&node, run_id, Topic::State, "state")?)
        } else {
            None
        };
        let stale_after = u64::from(plan.s.scenario.runtime.stale_after.max(1));
        Ok(Self {
            _node: node,
            roles,
            silent_after_ns: stale_after.saturating_mul(plan.s.period_ns),
            state,
            first: None,
            tail: Vec::with_capacity(TAIL),
            last: None,
        })
    }

    /// Waits until every external role publishes. `Ok(false)` on a stop request.
    pub fn wait_connected(&mut self, plan: &Plan) -> Result<bool, CliError> {
        let timeout = Duration::from_nanos(plan.s.connect_timeout_ns());
        let connected = poll_for(timeout, Duration::from_millis(5), || {
            self.poll();
            if self.roles.iter().all(|r| r.seen) {
                return Some(true);
            }
            signal::stop_requested().then_some(false)
        });
        connected.ok_or_else(|| self.not_connected(plan))
    }

    /// Why the roles not yet seen did not connect: each one's topic and the payload it holds.
    fn not_connected(&self, plan: &Plan) -> CliError {
        let missing: Vec<String> = self
            .roles
            .iter()
            .filter(|r| !r.seen)
            .map(|r| {
                let t = r.role.output().map(|t| t.service_name(&plan.s.run_id));
                let t = t.unwrap_or_default();
                let held = held_payload(&self._node, &t).unwrap_or_default();
                format!(
                    "{} (nothing publishes on {t}, which holds {held}: iceoryx2 refuses \
                     an outside side whose payload type, size or alignment differs \
                     with IncompatibleTypes; compare with `obsloop schema`)",
                    r.role,
                )
            })
            .collect();
        CliError::Failed(format!(
            "external {} did not connect within {} s (--connect-timeout)",
            missing.join(", "),
            plan.s.connect_timeout_s
        ))
    }

    /// Takes what the external roles published since the last call. Returns the roles that
    /// were present and are gone before their last tick (`death`; one that leaves after it has
    /// ended has finished), and those found `silent` ([`Role::silent_now`]).
    pub fn poll(&mut self) -> Vec<(Process, FaultKind)> {
        let now = clock::now_ns();
        let states = self.take_states();
        let mut found = Vec::new();
        for r in &mut self.roles {
            let mut d = (r.out.drain)();
            if r.role == Process::Plant {
                d.any |= states.any;
                d.last |= states.last;
            }
            r.finished |= d.last;
            if d.any {
                r.last_out_ns = Some(now);
            }
            let fed = (r.out.fed)();
            if (r.out.publishers)() > 0 {
                r.seen = true;
                if r.silent_now(now, fed, self.silent_after_ns) {
                    r.silent = true;
                    found.push((r.role, FaultKind::Silent));
                }
            } else if r.seen {
                r.seen = false;
                if !r.finished && !r.silent {
                    found.push((r.role, FaultKind::Death));
                }
            }
        }
        found
    }

    /// Tells the processes that publish `role`'s output to stop (SIGTERM), never this one.
    /// Returns their pids.
    pub fn stop(&self, role: Process) -> Vec<i32> {
        let me = std::process::id() as i32;
        let pids: Vec<i32> = self
            .roles
            .iter()
            .filter(|r| r.role == role)
            .flat_map(|r| (r.out.publisher_pids)())
            .filter(|&p| p > 1 && p != me)
            .collect();
        for &p in &pids {
            // SAFETY: kill(2) on a pid the role's iceoryx2 node registered as its own.
            unsafe { libc::kill(p, libc::SIGTERM) };
        }
        pids
    }

    /// An external plant's states: its first, its last and its tail.
    fn take_states(&mut self) -> Drained {
        let mut d = Drained::default();
        while let Some(Ok(Some(m))) = self.state.as_ref().map(|s| s.take()) {
            d.any = true;
            self.first.get_or_insert(m);
            if self.tail.len() == TAIL {
                self.tail.remove(0);
            }
            self.tail.push(StateAt {
                seq: m.h.seq,
                x: m.x.as_slice().to_vec(),
            });
            self.last = Some(m);
        }
        d.last = self.last.is_some_and(|m| m.h.is_last());
        d
    }

    /// What the launcher saw of an external plant, as the plant's report and ready line, so
    /// the summary reads it like the built-in plant's (its tick grid, last states). The
    /// plant-side counters (deadline misses, late controls) only a plant can measure.
    pub fn write_plant_files(&self, dir: &Path) -> std::io::Result<()> {
        let Some(first) = self.first else {
            return Ok(());
        };
        let h = first.h;
        let ready = Ready {
            pid: 0,
            t_ns: h.t_pub_ns,
            t0_ns: Some(h.t_tick_ns.saturating_sub(h.seq * h.period_ns)),
            period_ns: Some(h.period_ns),
            ticks: None,
        };
        append_ready(dir, Process::Plant, &ready)?;
        let last = self.last.unwrap_or(first);
        let report = ProcessReport {
            name: Process::Plant,
            pid: 0,
            histograms: Default::default(),
            counters: None,
            faults: Vec::new(),
            faults_unlisted: 0,
            end: None,
            rss_start_kib: None,
            rss_end_kib: None,
            core: None,
            realtime: false,
            detail: Detail::Plant(PlantReport {
                ticks: last.h.seq + 1,
                rate_hz: if h.period_ns > 0 {
                    1e9 / h.period_ns as f64
                } else {
                    0.0
                },
                state_final: last.x.as_slice().to_vec(),
                state_tail: self.tail.clone(),
                ..PlantReport::default()
            }),
        };
        let text = serde_json::to_string_pretty(&report).map_err(std::io::Error::other)?;
        std::fs::write(RunDir::new(dir).report(Process::Plant), text)
    }
}
