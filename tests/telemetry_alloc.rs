//! The telemetry publishing path allocates nothing: what the stage runner does every tenth of a
//! second (record into the windowed histogram, roll the window, read the percentiles, loan,
//! write and send the sample on the process's telemetry topic), 2,000 times over real iceoryx2
//! shared memory with a `top` board subscribed and draining, counted by the counting global
//! allocator after a warm-up. (`tests/relay_alloc.rs` and `tests/controller_alloc.rs` count the
//! whole runner, telemetry included, over a 2 s loop.)

#[path = "common/alloc_count.rs"]
mod alloc_count;

use alloc_count::allocations_during;
use obsloop::runtime::msg::{TelemetryMsg, Values};
use obsloop::runtime::telemetry::{Hist, Telemetry, stats};
use obsloop::runtime::top::Board;
use obsloop::runtime::{Process, node, shm};

#[global_allocator]
static A: alloc_count::Counting = alloc_count::Counting;

const WARM_UP: u64 = 200;
const COUNTED: u64 = 2000;

#[test]
fn publishing_telemetry_allocates_nothing() {
    let id = format!("telemalloc-{}", std::process::id());
    let n = node::create(&id, "telemetry-alloc").unwrap();
    // The counter must see this thread's allocations at all, or a zero proves nothing.
    assert!(allocations_during(|| drop(std::hint::black_box(vec![1u8; 16]))) > 0);
    let mut tele = Telemetry::open(&n, &id, Process::Ekf, 1_000_000).unwrap();
    let mut board = Board::attach(&n, &id).unwrap();
    let mut total = Hist::new("ekf");
    let x = Values::from_slice(&[1.0, 2.0, 3.0, 4.0]).unwrap();
    let mut k = 0u64;
    // One sample as the runner sends it: the window rolled at a simulated 0.1 s per sample,
    // so the counted stretch rolls many full seconds.
    let mut step = |k: u64| {
        let now = 1_000_000_000 + k * 100_000_000;
        total.record_ns(1_000 + k % 500);
        tele.delay.record_ns(1_000 + k % 500);
        let t = TelemetryMsg {
            tick: k * 100,
            ticks: k * 100,
            window: tele.delay.roll(now),
            total: stats(&total.h),
            x,
            sigma: x,
            ..TelemetryMsg::default()
        };
        tele.publish(t, now, false);
    };
    while k < WARM_UP {
        step(k);
        board.poll().unwrap();
        k += 1;
    }
    let received = board.received;
    // Only the publishing side is counted; the board drains between samples.
    let mut allocs = 0;
    while k < WARM_UP + COUNTED {
        allocs += allocations_during(|| step(k));
        board.poll().unwrap();
        k += 1;
    }
    assert_eq!(tele.failed, 0, "sends failed");
    assert_eq!(
        board.received - received,
        COUNTED,
        "samples the board received"
    );
    let last = board.latest(Process::Ekf).unwrap();
    assert_eq!(last.tick, (k - 1) * 100);
    assert_eq!(last.x, x);
    assert!(last.window.count > 0 && last.window.count < last.total.count);
    assert_eq!(allocs, 0, "allocations in {COUNTED} telemetry samples");
    drop(board);
    drop(tele);
    drop(n);
    shm::remove_run_files(std::path::Path::new("/dev/shm"), &id);
}
