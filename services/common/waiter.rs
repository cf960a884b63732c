//! The three ways a downstream stage waits for its input.
//!
//! - `event`: block on the topic's iceoryx2 event listener; on every wake the caller drains all
//!   queued samples (events may coalesce or be lost, samples are not).
//! - `spin`: poll the subscriber in a busy loop.
//! - `hybrid`: time-triggered. From the last input's tick time and period the next input's tick
//!   is known; sleep until `lead` before it (plus the layout's offset), then poll until the input
//!   is there or a quarter period has passed, and try again at the next tick.

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::ipc;
use obsloop::transport::Header;

use super::clock::{now_ns, sleep_until_ns};
use super::signal::stop_requested;

/// Give up on an upstream that never starts after this long.
pub const SILENT_BEFORE_FIRST_NS: u64 = 30_000_000_000;
/// ... or that stops sending for this long.
pub const SILENT_AFTER_NS: u64 = 3_000_000_000;

pub enum Mode {
    Event(Box<Listener<ipc::Service>>),
    Spin,
    Hybrid { lead_ns: u64, offset_ns: u64 },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Ready,
    Stop,
    Silent,
}

pub struct Waiter {
    mode: Mode,
    next_tick_ns: Option<u64>,
    period_ns: u64,
    last_input_ns: u64,
    seen_any: bool,
}

/// What a wait ends with, if anything: the input, a stop request, or upstream silence.
fn done(ready: bool, last_input_ns: &mut u64, seen_any: bool) -> Option<Outcome> {
    let now = now_ns();
    let limit = if seen_any {
        SILENT_AFTER_NS
    } else {
        SILENT_BEFORE_FIRST_NS
    };
    if ready {
        *last_input_ns = now;
        Some(Outcome::Ready)
    } else if stop_requested() {
        Some(Outcome::Stop)
    } else if now.saturating_sub(*last_input_ns) > limit {
        Some(Outcome::Silent)
    } else {
        None
    }
}

impl Waiter {
    pub fn new(mode: Mode, period_ns: u64) -> Self {
        Self {
            mode,
            next_tick_ns: None,
            period_ns,
            last_input_ns: now_ns(),
            seen_any: false,
        }
    }

    /// Tell the waiter an input arrived: the next one is due one period after its tick.
    #[inline]
    pub fn saw(&mut self, h: &Header) {
        if h.period_ns > 0 {
            self.period_ns = h.period_ns;
        }
        self.next_tick_ns = Some(h.t_tick_ns + self.period_ns);
        self.seen_any = true;
    }

    /// Returns when `ready()` holds, on a termination request, or when upstream went silent.
    #[inline]
    pub fn wait(&mut self, mut ready: impl FnMut() -> bool) -> Outcome {
        if ready() {
            self.last_input_ns = now_ns();
            return Outcome::Ready;
        }
        match &self.mode {
            Mode::Spin => loop {
                for _ in 0..4096 {
                    if ready() {
                        self.last_input_ns = now_ns();
                        return Outcome::Ready;
                    }
                    std::hint::spin_loop();
                }
                if let Some(o) = done(false, &mut self.last_input_ns, self.seen_any) {
                    return o;
                }
            },
            Mode::Event(listener) => loop {
                let _ = listener.timed_wait(|_| {}, core::time::Duration::from_millis(10));
                let r = ready();
                if let Some(o) = done(r, &mut self.last_input_ns, self.seen_any) {
                    return o;
                }
            },
            &Mode::Hybrid { lead_ns, offset_ns } => {
                let Some(mut t) = self.next_tick_ns else {
                    // Before the first input there is no schedule yet: poll gently.
                    loop {
                        sleep_until_ns(now_ns() + 50_000);
                        let r = ready();
                        if let Some(o) = done(r, &mut self.last_input_ns, self.seen_any) {
                            return o;
                        }
                    }
                };
                loop {
                    let wake = (t + offset_ns).saturating_sub(lead_ns);
                    if now_ns() < wake {
                        sleep_until_ns(wake);
                    }
                    let give_up = t + offset_ns + self.period_ns / 4;
                    loop {
                        if ready() {
                            self.last_input_ns = now_ns();
                            return Outcome::Ready;
                        }
                        if now_ns() >= give_up {
                            break;
                        }
                        std::hint::spin_loop();
                    }
                    if let Some(o) = done(false, &mut self.last_input_ns, self.seen_any) {
                        return o;
                    }
                    t += self.period_ns;
                }
            }
        }
    }
}
