//! The one "look until a deadline" loop of the processes and commands around the stages (the
//! connect waits, a controller's verdict, a run showing up, a remote reply). The stages' own
//! tick waits are [`crate::pipeline::waiter`]'s, not this: they wait on a schedule, not for a condition.

use std::time::{Duration, Instant};

/// Calls `look` until it returns `Some`, sleeping `every` between looks, and returns what it
/// found; `None` once `deadline` has passed. `look` runs at least once and once more at the
/// deadline, so a condition that holds by then is never reported as a timeout. A `look` that
/// can fail or be stopped returns `Some(Err(..))` or `Some(stopped)` to end the wait early.
pub fn poll_until<T>(
    deadline: Instant,
    every: Duration,
    mut look: impl FnMut() -> Option<T>,
) -> Option<T> {
    loop {
        if let Some(found) = look() {
            return Some(found);
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return None;
        }
        std::thread::sleep(every.min(left));
    }
}

/// [`poll_until`] `timeout` from now.
pub fn poll_for<T>(
    timeout: Duration,
    every: Duration,
    look: impl FnMut() -> Option<T>,
) -> Option<T> {
    poll_until(Instant::now() + timeout, every, look)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn returns_what_the_look_found_and_counts_every_look() {
        let mut looks = 0;
        let found = poll_for(Duration::from_secs(5), Duration::ZERO, || {
            looks += 1;
            (looks == 3).then_some("third")
        });
        assert_eq!((found, looks), (Some("third"), 3));
    }

    #[test]
    fn a_passed_deadline_still_looks_once() {
        let mut looks = 0;
        let past = Instant::now() - Duration::from_millis(1);
        let found: Option<()> = poll_until(past, Duration::from_millis(1), || {
            looks += 1;
            None
        });
        assert_eq!((found, looks), (None, 1));
    }

    #[test]
    fn gives_up_after_the_deadline_with_a_last_look_at_it() {
        let deadline = Instant::now() + Duration::from_millis(30);
        let mut last = Instant::now();
        let found: Option<()> = poll_until(deadline, Duration::from_millis(7), || {
            last = Instant::now();
            None
        });
        assert_eq!(found, None);
        assert!(last >= deadline, "the last look came before the deadline");
    }
}
