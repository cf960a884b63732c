//! A loan/send/receive cycle over `obsloop::runtime::pool_rc::Ipc` allocates nothing once warmed up,
//! where the same cycle over `ipc::Service` allocates on every loan (iceoryx2 issue #101), and
//! the two service types talk to each other: measured with a counting global allocator. Both
//! receive through the runtime's own port, `obsloop::runtime::ports::Input` (its
//! `take_sample`: the sample itself, read in place).

#[path = "common/alloc_count.rs"]
mod alloc_count;

use iceoryx2::config::Config;
use iceoryx2::node::{Node, NodeBuilder};
use iceoryx2::prelude::ipc;
use iceoryx2::service::Service;

use obsloop::runtime::msg::{ControlMsg, GainsMsg};
use obsloop::runtime::ports::{Input, open_topic};
use obsloop::runtime::topics::{self, Topic};
use obsloop::runtime::{pool_rc, shm};

#[global_allocator]
static A: alloc_count::Counting = alloc_count::Counting;

const WARM_UP: u64 = 100;
const CYCLES: u64 = 10_000;

/// One test's run id and config; removes the run's management segment when the test is done.
struct Run {
    id: String,
    config: Config,
}

impl Run {
    fn new(tag: &str) -> Self {
        let id = format!("poolrc-{}-{tag}", std::process::id());
        let config = topics::config(&id).unwrap();
        Self { id, config }
    }

    fn node<S: Service>(&self) -> Node<S> {
        NodeBuilder::new()
            .config(&self.config)
            .create::<S>()
            .unwrap()
    }
}

impl Drop for Run {
    fn drop(&mut self) {
        shm::remove_run_segments(std::path::Path::new("/dev/shm"), &self.id);
    }
}

/// A gain set numbered `seq` (`gains` allows several publishers, a loop topic one).
fn set(seq: u64) -> GainsMsg {
    GainsMsg {
        version: seq,
        t_pub_ns: seq.wrapping_mul(7),
        ..GainsMsg::default()
    }
}

fn message(seq: u64) -> ControlMsg {
    let mut m = ControlMsg::default();
    m.h.seq = seq;
    m.gain_version = seq.wrapping_mul(3);
    m
}

/// The allocations of `CYCLES` loan → write → send → receive cycles on the loop's control topic
/// after `WARM_UP` of them, and how many samples arrived intact.
fn steady_state_allocations<S: Service>(tag: &str) -> (u64, u64) {
    let run = Run::new(tag);
    let node = run.node::<S>();
    let topic = open_topic::<S, ControlMsg>(&node, &run.id, Topic::Control).unwrap();
    let publisher = topic.publisher_builder().create().unwrap();
    let subscriber = Input::subscribe(&topic, "control").unwrap();

    let mut intact = 0;
    let mut cycle = |seq: u64| {
        let sample = publisher.loan_uninit().unwrap();
        sample.write_payload(message(seq)).send().unwrap();
        // The sample itself, compared in place in shared memory (zero-copy, as before).
        if let Some(received) = subscriber.take_sample().unwrap()
            && *received == message(seq)
        {
            intact += 1;
        }
    };
    for seq in 0..WARM_UP {
        cycle(seq);
    }
    let allocations = alloc_count::allocations_during(|| {
        for seq in WARM_UP..WARM_UP + CYCLES {
            cycle(seq);
        }
    });
    (allocations, intact - WARM_UP)
}

#[test]
fn pool_rc_service_cycles_allocate_nothing() {
    let (allocations, intact) = steady_state_allocations::<pool_rc::Ipc>("pool");
    eprintln!(
        "pool_rc::Ipc: {allocations} allocations in {CYCLES} cycles ({:.3}/cycle)",
        allocations as f64 / CYCLES as f64
    );
    assert_eq!(intact, CYCLES, "samples lost or corrupted");
    assert_eq!(allocations, 0, "allocations in {CYCLES} cycles");
}

#[test]
fn ipc_service_cycles_allocate_on_every_loan() {
    let (allocations, intact) = steady_state_allocations::<ipc::Service>("ipc");
    eprintln!(
        "ipc::Service: {allocations} allocations in {CYCLES} cycles ({:.3}/cycle)",
        allocations as f64 / CYCLES as f64
    );
    assert_eq!(intact, CYCLES, "samples lost or corrupted");
    assert!(
        allocations >= CYCLES,
        "only {allocations} allocations in {CYCLES} cycles: has iceoryx2 fixed issue #101?"
    );
}

#[test]
fn pool_rc_and_ipc_nodes_exchange_samples() {
    let run = Run::new("interop");
    let plain = run.node::<ipc::Service>();
    let pooled = run.node::<pool_rc::Ipc>();
    // `gains` allows several publishers (a loop topic allows one).
    let plain_topic = open_topic::<ipc::Service, GainsMsg>(&plain, &run.id, Topic::Gains).unwrap();
    let pooled_topic =
        open_topic::<pool_rc::Ipc, GainsMsg>(&pooled, &run.id, Topic::Gains).unwrap();
    let plain_pub = plain_topic.publisher_builder().create().unwrap();
    let plain_sub = Input::subscribe(&plain_topic, "plain").unwrap();
    let pooled_pub = pooled_topic.publisher_builder().create().unwrap();
    let pooled_sub = Input::subscribe(&pooled_topic, "pooled").unwrap();

    for seq in 0..10 {
        // ipc::Service → pool_rc::Ipc (each subscriber sees every publisher, its own too).
        plain_pub
            .loan_uninit()
            .unwrap()
            .write_payload(set(2 * seq))
            .send()
            .unwrap();
        let got = pooled_sub
            .take_sample()
            .unwrap()
            .expect("pooled node received nothing");
        assert_eq!(*got, set(2 * seq));
        drop(got);
        assert_eq!(*plain_sub.take_sample().unwrap().unwrap(), set(2 * seq));

        // pool_rc::Ipc → ipc::Service.
        pooled_pub
            .loan_uninit()
            .unwrap()
            .write_payload(set(2 * seq + 1))
            .send()
            .unwrap();
        let got = plain_sub
            .take_sample()
            .unwrap()
            .expect("ipc node received nothing");
        assert_eq!(*got, set(2 * seq + 1));
        drop(got);
        assert_eq!(
            *pooled_sub.take_sample().unwrap().unwrap(),
            set(2 * seq + 1)
        );
    }
    assert!(plain_sub.take_sample().unwrap().is_none());
    assert!(pooled_sub.take_sample().unwrap().is_none());
}
