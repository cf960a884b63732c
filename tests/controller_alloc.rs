//! The controller process's real per-tick path (the stage runner's `Runner::wake` with the
//! `ControllerTask`: take a queued gain set, receive the estimate, compute, publish, post the
//! outcome), run 10 000 times over iceoryx2 under a counting allocator after warm-up, including
//! a set refused for exceeding the sampled-data bound (the joint admission check runs on every set),
//! the ticks that swap in a new gain set and that refuse a stale one, and the safety envelope's
//! paths (an estimate outside it gets the LQR law, a non-finite one no control).
//!
//! Zero allocations, counted process-wide, including inside iceoryx2: its `ipc::Service` would
//! allocate one `Rc` per loaned sample, which `obsloop::runtime::Ipc` takes from a recycling
//! pool instead (`crates/runtime/src/transport/pool_rc.rs`; `tests/pool_rc_alloc.rs` shows the difference).

#[path = "common/alloc_count.rs"]
mod alloc_count;

use alloc_count::process_allocations_during;
use nalgebra::{DefaultAllocator, Dim, OVector, U1};
use obsloop::controller::Envelope;
use obsloop::dims::{Alloc, InputDim};
use obsloop::fault::FaultKind;
use obsloop::runtime::msg::{ControlMsg, EstimateMsg, GainsMsg, Header};
use obsloop::runtime::ports::{Input, open_topic};
use obsloop::runtime::runner::Runner;
use obsloop::runtime::settings::{LoopArgs, Settings};
use obsloop::runtime::tasks::ControllerTask;
use obsloop::runtime::topics::Topic;
use obsloop::runtime::{clock, node, shm};
use obsloop::scenario::WaitStrategy;
use obsloop::scenario::{COMPILED_DIMS, Scenario, SizedScenario, WithDims};

#[global_allocator]
static GLOBAL: alloc_count::Counting = alloc_count::Counting;

struct Body(String);

impl WithDims for Body {
    type Output = ();
    fn run<N: Dim, NU: InputDim, M: Dim>(self, f: &SizedScenario<N, NU, M>)
    where
        DefaultAllocator: Alloc<N, NU, M>,
    {
        let (nd, pd, _) = f.dims();
        let id = self.0;
        // Event: the runner also bumps the control topic's wake counter after each control.
        let args = LoopArgs {
            wait: Some(WaitStrategy::Event),
            duration: Some(obsloop::dims::MAX_SECONDS),
            out: Some(std::env::temp_dir().join(&id)),
            ..LoopArgs::for_scenario("holonomic")
        };
        let s = Settings::resolve(args, id.clone(), false, false).unwrap();
        let node = node::create(&id, "alloc-test").unwrap();
        // An envelope every estimate of the main phases lies well inside (|x_i| ≤ 10).
        let x_ref = OVector::<f64, N>::from_element_generic(nd, U1, 10.0);
        let envelope = Envelope::around(&f.lqr, &[&x_ref], 1e6);
        let ctrl = obsloop::controller::Controller::new(f.lqr.clone(), f.gains.clone())
            .with_envelope(envelope);
        let mut tick = Runner::new(&node, &s, ControllerTask::new(ctrl, s.period_ns)).unwrap();
        let est_pub = open_topic::<_, EstimateMsg>(&node, &id, Topic::Estimate)
            .unwrap()
            .publisher_builder()
            .create()
            .unwrap();
        let gains_pub = open_topic::<_, GainsMsg>(&node, &id, Topic::Gains)
            .unwrap()
            .publisher_builder()
            .create()
            .unwrap();
        let ctl_sub = Input::<ControlMsg>::open(&node, &id, Topic::Control, "control").unwrap();
        let start = f.start_gains();
        let k = start.as_array();
        let k = [0, 1, 2, 3].map(|j| k[j].as_slice());
        let set = |version| GainsMsg::from_lists(version, k).unwrap();
        // Beyond the sampled-data bound at the run's 1 kHz (holonomic: 1999): refused.
        let wild_k1 = vec![5000.0; pd.value()];
        let wild = GainsMsg::from_lists(3, [&wild_k1, k[1], k[2], k[3]]).unwrap();

        let mut allocs_per_phase = Vec::new();
        let mut heavy = Vec::with_capacity(16);
        for (phase, n) in [("warm-up", 200u64), ("measured", 10_000)] {
            let base = if phase == "warm-up" { 0 } else { 200 };
            let mut phase_allocs = 0;
            for i in 0..n {
                let seq = base + i;
                // Outside the counted window: the test's own publishing.
                // The first set connects the gains subscriber to its publisher (start-up work).
                if phase == "warm-up" && i == 100 {
                    gains_pub.send_copy(set(1)).unwrap();
                }
                if phase == "measured" && i == 5000 {
                    gains_pub.send_copy(set(2)).unwrap();
                }
                if phase == "measured" && i == 7000 {
                    gains_pub.send_copy(set(2)).unwrap(); // stale: refused
                }
                if phase == "measured" && i == 8000 {
                    gains_pub.send_copy(wild).unwrap(); // over the bound: refused
                }
                let mut est = EstimateMsg {
                    h: Header {
                        seq,
                        // Fresh: this tick is happening now (the controller drops stale ones).
                        t_tick_ns: clock::now_ns(),
                        t_pub_ns: 1,
                        period_ns: 1_000_000,
                        ..Header::default()
                    },
                    ..EstimateMsg::default()
                };
                est.x_hat
                    .set(&OVector::<f64, N>::from_fn_generic(nd, U1, |r, _| {
                        4.0 - 0.001 * (seq as f64) + r as f64
                    }));
                est_pub.send_copy(est).unwrap();

                let (published, spent) = process_allocations_during(|| tick.wake().unwrap());
                phase_allocs += spent;
                if spent > 0 && heavy.len() < heavy.capacity() {
                    heavy.push((phase, i, spent));
                }

                assert_eq!(published, 1, "tick {seq} published {published} controls");
                let c = ctl_sub.take().unwrap().expect("a control per estimate");
                assert_eq!(c.h.seq, seq);
                assert!(c.u.get(pd).unwrap().iter().all(|v| v.is_finite()));
                let version = match (phase, i) {
                    ("warm-up", ..100) => 0,
                    ("warm-up", _) | ("measured", ..5000) => 1,
                    _ => 2,
                };
                assert_eq!(c.gain_version, version, "tick {seq}");
            }
            allocs_per_phase.push((phase, phase_allocs));
        }
        // A stale estimate (tick 1, arriving when the schedule the first estimate set is well
        // past it) is dropped: nothing published, counted, and no allocation on that path.
        std::thread::sleep(std::time::Duration::from_millis(10));
        let mut old = EstimateMsg {
            h: Header {
                seq: 1,
                t_tick_ns: 1,
                period_ns: 1_000_000,
                ..Header::default()
            },
            ..EstimateMsg::default()
        };
        old.x_hat
            .set(&OVector::<f64, N>::from_element_generic(nd, U1, 1.0));
        est_pub.send_copy(old).unwrap();
        let ((stale_published, past_end), stale_allocs) =
            process_allocations_during(|| (tick.wake().unwrap(), tick.idle()));
        assert_eq!(
            stale_published, 0,
            "a control was published for a stale estimate"
        );
        assert!(ctl_sub.take().unwrap().is_none());
        assert_eq!(tick.stale_inputs, 1);
        assert!(!past_end);
        assert_eq!(stale_allocs, 0, "the stale path allocated");
        assert_eq!(
            tick.task
                .swaps
                .iter()
                .map(|s| (s.version, s.tick))
                .collect::<Vec<_>>(),
            [(1, 100), (2, 5200)]
        );
        // The stale set and the one over the bound; the version in force stays 2.
        assert_eq!(tick.task.rejected, 2);
        assert_eq!(tick.task.gain_version(), 2);
        assert_eq!(tick.seq().lost, 0);

        // The envelope: far outside (the LQR law), not finite (nothing), inside again.
        let far = OVector::<f64, N>::from_element_generic(nd, U1, 1e8);
        let nan = OVector::<f64, N>::from_element_generic(nd, U1, f64::NAN);
        let mut published = [0; 3];
        let mut envelope_allocs = 0;
        for (i, x) in [&far, &nan, &x_ref].into_iter().enumerate() {
            let mut est = EstimateMsg {
                h: Header {
                    seq: 20_000 + i as u64,
                    t_tick_ns: clock::now_ns(),
                    t_pub_ns: 1,
                    period_ns: 1_000_000,
                    ..Header::default()
                },
                ..EstimateMsg::default()
            };
            est.x_hat.set(x);
            est_pub.send_copy(est).unwrap();
            let (p, spent) = process_allocations_during(|| tick.wake().unwrap());
            published[i] = p;
            envelope_allocs += spent;
        }
        assert_eq!(envelope_allocs, 0, "allocations on the envelope's paths");
        assert_eq!(
            published,
            [1, 0, 1],
            "far: a control; NaN: none; inside: one"
        );
        let lqr_u = -(&f.lqr.k * &far);
        let c = ctl_sub.take().unwrap().expect("the far control");
        assert_eq!(c.h.seq, 20_000);
        let u = c.u.get(pd).unwrap();
        assert!(
            (&u - &lqr_u).amax() <= 1e-9 * lqr_u.amax(),
            "outside the envelope the control is the LQR law: {u} against {lqr_u}"
        );
        assert_eq!(ctl_sub.take().unwrap().map(|c| c.h.seq), Some(20_002));
        let kinds: Vec<_> = tick.task.faults.faults().iter().map(|f| f.kind).collect();
        assert_eq!(kinds, [FaultKind::Envelope, FaultKind::Hold]);
        assert_eq!((tick.task.fallbacks, tick.task.holds), (1, 1));
        assert_eq!(
            allocs_per_phase[1],
            ("measured", 0),
            "allocations after warm-up: {allocs_per_phase:?}; ticks that allocated: {heavy:?}"
        );
    }
}

/// `harness = false`: libtest's output capture allocates on every `eprintln!` (the refused gain
/// set is logged), which a real process's unbuffered stderr does not.
fn main() {
    // holonomic at fixed sizes; (5, 2, 3) at run-time sizes (not compiled in).
    for (tag, scenario) in [("h", "holonomic"), ("d", "tests/data/linear-5-2-3.toml")] {
        let id = format!("alloc-{tag}-{}", std::process::id());
        let sc = Scenario::load(scenario).unwrap();
        assert_eq!(
            (sc.n(), sc.p(), sc.m()) == (5, 2, 3),
            !COMPILED_DIMS.contains(&(sc.n(), sc.p(), sc.m()))
        );
        sc.with_dims(Body(id.clone())).unwrap();
        // The node is gone; iceoryx2's per-prefix management segment would stay for good.
        shm::remove_run_files(std::path::Path::new("/dev/shm"), &id);
        println!(
            "controller_alloc {scenario}: 10000 ticks (receive, gains, compute, publish), zero allocations: ok"
        );
    }
}
