//! Loop stages run by outside processes (`--external`): what the launcher tells their authors,
//! how it waits for them to connect, and how it watches them while the loop runs.
//!
//! A stage is *present* once a publisher is on its output topic. The launcher subscribes to each
//! external role's output: a role whose publisher vanishes (dead-node clean-up removes a killed
//! process's ports) before its last tick went out has died, and a dead plant ends the run, as
//! the built-in plant's death does; one that leaves after its last tick has simply finished. An
//! external plant's tick grid and last states (for the final estimate error) come from what it
//! published.

use std::path::Path;

use iceoryx2::node::Node;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::PortFactory;
use obsloop::runtime::msg::{ControlMsg, EstimateMsg, MeasurementMsg, StateMsg};
use obsloop::runtime::report::{Detail, PlantReport, ProcessReport, Ready, StateAt};
use obsloop::runtime::runner::Stamped;
use obsloop::runtime::telemetry::append_ready;
use obsloop::runtime::topics::{Topic, held_payload, open_topic};
use obsloop::runtime::{Ipc, Process, clock, contract::CONTRACT_VERSION, node, signal};

use super::{CliError, Plan};

/// States kept for the final estimate-error comparison (as the built-in plant keeps).
const TAIL: usize = 64;

/// One external role's output topic, as the launcher watches it.
struct Output {
    /// How many publishers it has.
    publishers: Box<dyn Fn() -> usize>,
    /// Drains what was published since the last call; `true` if the last tick was among it.
    /// (The plant's states are taken by [`ExternalWatch::take_states`] instead.)
    drain: Box<dyn FnMut() -> bool>,
}

fn output<T: Stamped>(node: &Node<Ipc>, run_id: &str, topic: Topic) -> Result<Output, CliError> {
    let f = open_topic::<_, T>(node, run_id, topic)?;
    let sub = if topic == Topic::State {
        None
    } else {
        Some(
            f.subscriber_builder()
                .create()
                .map_err(CliError::failed("launcher subscriber"))?,
        )
    };
    Ok(Output {
        publishers: Box::new(move || f.dynamic_config().number_of_publishers()),
        drain: Box::new(move || {
            let mut last = false;
            while let Some(Ok(Some(sample))) = sub.as_ref().map(|s| s.receive()) {
                last |= sample.payload().header().is_last();
            }
            last
        }),
    })
}

/// The watch on `role`'s output topic.
fn output_of(node: &Node<Ipc>, run_id: &str, role: Process) -> Result<Output, CliError> {
    match role {
        Process::Plant => output::<StateMsg>(node, run_id, Topic::State),
        Process::Sensor => output::<MeasurementMsg>(node, run_id, Topic::Measurement),
        Process::Ekf => output::<EstimateMsg>(node, run_id, Topic::Estimate),
        Process::Controller => output::<ControlMsg>(node, run_id, Topic::Control),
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
            plan.s.args.connect_timeout,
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
        plan.s.out.join("run.json").display()
    );
}

/// One external role: its output, whether it has published, whether its last tick went out.
struct Role {
    role: Process,
    out: Output,
    seen: bool,
    finished: bool,
}

/// The launcher's view of the external roles.
pub struct ExternalWatch {
    _node: Node<Ipc>,
    roles: Vec<Role>,
    state: Option<Subscriber<Ipc, StateMsg, ()>>,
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
                })
            })
            .collect::<Result<_, CliError>>()?;
        let state = if plan.external.contains(&Process::Plant) {
            Some(
                open_topic::<_, StateMsg>(&node, run_id, Topic::State)?
                    .subscriber_builder()
                    .create()
                    .map_err(CliError::failed("launcher state subscriber"))?,
            )
        } else {
            None
        };
        Ok(Self {
            _node: node,
            roles,
            state,
            first: None,
            tail: Vec::with_capacity(TAIL),
            last: None,
        })
    }

    /// Waits until every external role publishes. `Ok(false)` on a stop request.
    pub fn wait_connected(&mut self, plan: &Plan) -> Result<bool, CliError> {
        let deadline = clock::now_ns() + plan.s.connect_timeout_ns();
        loop {
            self.poll();
            if self.roles.iter().all(|r| r.seen) {
                return Ok(true);
            }
            if signal::stop_requested() {
                return Ok(false);
            }
            if clock::now_ns() > deadline {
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
                return Err(CliError::Failed(format!(
                    "external {} did not connect within {} s (--connect-timeout)",
                    missing.join(", "),
                    plan.s.args.connect_timeout
                )));
            }
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
    }

    /// Takes what the external roles published since the last call. Returns the roles that
    /// were present and are gone before their last tick (one that leaves after it has ended).
    pub fn poll(&mut self) -> Vec<Process> {
        let plant_done = self.take_states();
        let mut gone = Vec::new();
        for r in &mut self.roles {
            r.finished |= (r.out.drain)() || (r.role == Process::Plant && plant_done);
            if (r.out.publishers)() > 0 {
                r.seen = true;
            } else if r.seen {
                r.seen = false;
                if !r.finished {
                    gone.push(r.role);
                }
            }
        }
        gone
    }

    /// An external plant's states: its first, its last and its tail. Returns whether the last
    /// tick's state has arrived.
    fn take_states(&mut self) -> bool {
        while let Some(Ok(Some(sample))) = self.state.as_ref().map(|s| s.receive()) {
            let m = *sample.payload();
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
        self.last.is_some_and(|m| m.h.is_last())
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
        std::fs::write(dir.join("plant.json"), text)
    }
}
