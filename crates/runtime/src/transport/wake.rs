//! The `event` strategy's wake-up: one 32-bit counter per topic in shared memory, bumped by the
//! publisher after each sample and waited on with a futex by the subscriber.
//!
//! iceoryx2 0.10's recommended event concept is a Unix datagram socket (a wake-up costs a socket
//! send and receive, so an event pipeline pays a socket per hop), and its semaphore concept
//! implements timed waits on the monotonic clock by polling. A futex is what both wrap: the
//! waiter sleeps in the kernel until the counter changes or the timeout passes, the notifier
//! wakes it with one syscall. No wake-up is lost: the waiter passes the counter value it last
//! saw, and the kernel refuses to sleep when the counter has moved on since.
//!
//! The counter lives in `/dev/shm/<run prefix><topic>.wake`, under the run's resource prefix, so
//! the run's clean-up removes it with the rest of the run's shared memory.

use std::os::fd::AsRawFd;
use std::sync::atomic::{AtomicU32, Ordering};

use obsloop_core::error::Error;

use crate::wire::topics::{Topic, resource_prefix};

/// The file suffix of a wake counter.
pub const SUFFIX: &str = ".wake";

/// The counter's size: one 32-bit word at the file's start.
pub const SIZE: usize = 4;

/// How many waiters a bump wakes: all of them (`INT_MAX`), since a topic may have several
/// (its stage, and any outside process that waits on it too).
pub const WAKE_ALL: i32 = i32::MAX;

/// `SYS_futex` by architecture (`uname -m`), for outside processes that call `syscall(2)`
/// themselves (Python's ctypes has no futex wrapper).
pub const SYS_FUTEX: [(&str, i64); 2] = [("x86_64", 202), ("aarch64", 98)];

/// The wake counter, specified for an outside process (`obsloop schema --json`, `rules.wake`):
/// everything [`Wake`] does, as data.
#[derive(Debug, Clone, serde::Serialize)]
pub struct WakeSpec {
    /// Where each topic's counter lives.
    pub file: &'static str,
    /// The file's size ([`SIZE`]).
    pub size_bytes: usize,
    /// What the file holds.
    pub word: &'static str,
    /// The word's byte order.
    pub byte_order: &'static str,
    /// Who creates the files, and when.
    pub created_by: &'static str,
    /// How to open and map a counter.
    pub open: &'static str,
    /// What a publisher does after each sample.
    pub bump: &'static str,
    /// Which futex operations (shared, not private).
    pub futex: &'static str,
    /// `FUTEX_WAKE`'s op code.
    pub futex_wake_op: i32,
    /// `FUTEX_WAIT`'s op code.
    pub futex_wait_op: i32,
    /// The `val` of `FUTEX_WAKE`: how many waiters.
    pub wake_count: i32,
    /// `SYS_futex` by `uname -m`.
    pub sys_futex: std::collections::BTreeMap<&'static str, i64>,
    /// How a subscriber waits without losing a wake-up.
    pub wait: &'static str,
    /// Under which strategy the bump is required.
    pub needed: &'static str,
    /// What happens when a publisher does not bump.
    pub missing_bump: &'static str,
}

/// [`WakeSpec`] of this build.
pub fn spec() -> WakeSpec {
    WakeSpec {
        file: "/dev/shm/<config.prefix><topic>.wake: each loop topic's `wake_file`",
        size_bytes: SIZE,
        word: "one u32 at offset 0, a counter that only ever goes up by 1 (wrapping at 2^32)",
        byte_order: "native (the host's own: little-endian on x86_64 and aarch64)",
        created_by: "the launcher (`obsloop run`), for every loop topic (state, measurement, \
                     estimate, control), before it starts any process; its clean-up removes it",
        open: "open(file, O_RDWR | O_CREAT, 0600) without O_TRUNC, ftruncate to 4 bytes if \
               shorter, mmap 4 bytes PROT_READ | PROT_WRITE, MAP_SHARED; never reset the value",
        bump: "after each sample is sent: add 1 to the word (atomic add, release order; a plain \
               load + store is that, since a topic has one publisher), then \
               futex(word, FUTEX_WAKE, wake_count)",
        futex: "shared: no FUTEX_PRIVATE_FLAG (op 1, not 129), since the waiter is another \
                process mapping the same file",
        futex_wake_op: libc::FUTEX_WAKE,
        futex_wait_op: libc::FUTEX_WAIT,
        wake_count: WAKE_ALL,
        sys_futex: SYS_FUTEX.into_iter().collect(),
        wait: "a subscriber reads the word (acquire), checks its queue, and if empty calls \
               futex(word, FUTEX_WAIT, the value read, timeout): the kernel returns at once if \
               the word has moved since, so no wake-up is lost; on every return drain all \
               queued samples (bumps coalesce)",
        needed: "under run.wait = event, by every publisher of a loop topic (obsloop's stages \
                 wait on their input's counter); under hybrid and spin nobody waits, and a bump \
                 is harmless",
        missing_bump: "a stage then finds each sample only at its futex timeout \
                       (run.event_timeout_ns), late and often stale; the run fails naming the \
                       topic and its counter",
    }
}

/// Where the wake counter of `topic` in run `run_id` lives.
pub fn path(run_id: &str, topic: Topic) -> std::path::PathBuf {
    std::path::Path::new(crate::transport::shm::SHM_DIR).join(format!(
        "{}{}{SUFFIX}",
        resource_prefix(run_id),
        topic.as_str()
    ))
}

/// Creates every loop topic's counter of run `run_id` (the launcher, before any stage starts):
/// a topic between two outside stages has no obsloop process to create it.
pub fn create_all(run_id: &str) -> Result<(), Error> {
    for t in Topic::LOOP {
        Wake::open(run_id, t)?;
    }
    Ok(())
}

/// A topic's wake counter, mapped into this process.
pub struct Wake {
    word: *const AtomicU32,
}

// SAFETY: the mapping is shared memory that lives as long as `Wake`; every access is atomic.
unsafe impl Send for Wake {}

impl Wake {
    /// Opens (or creates) the counter of `topic` in run `run_id`.
    pub fn open(run_id: &str, topic: Topic) -> Result<Self, Error> {
        let path = path(run_id, topic);
        let failed = |what: &str, e: std::io::Error| {
            Error::Failed(format!("wake counter {}: {what}: {e}", path.display()))
        };
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(|e| failed("open", e))?;
        if file.metadata().map_err(|e| failed("size", e))?.len() < SIZE as u64 {
            file.set_len(SIZE as u64).map_err(|e| failed("size", e))?;
        }
        // SAFETY: a fresh shared mapping of the file's first 4 bytes; checked for failure.
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                SIZE,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                file.as_raw_fd(),
                0,
            )
        };
        if p == libc::MAP_FAILED {
            return Err(failed("map", std::io::Error::last_os_error()));
        }
        Ok(Self {
            word: p.cast::<AtomicU32>(),
        })
    }

    fn word(&self) -> &AtomicU32 {
        // SAFETY: mapped, aligned (page start) and alive for `self`'s lifetime.
        unsafe { &*self.word }
    }

    /// The counter now: pass it to [`Wake::wait`] after checking for input.
    #[inline]
    pub fn seen(&self) -> u32 {
        self.word().load(Ordering::Acquire)
    }

    /// Wakes every waiter (after the sample it announces was sent).
    #[inline]
    pub fn notify(&self) {
        self.word().fetch_add(1, Ordering::Release);
        // SAFETY: FUTEX_WAKE on a valid shared word; no memory is passed beyond it.
        unsafe {
            libc::syscall(
                libc::SYS_futex,
                self.word,
                libc::FUTEX_WAKE,
                WAKE_ALL,
                std::ptr::null::<libc::timespec>(),
            );
        }
    }

    /// Sleeps until the counter differs from `seen` or `timeout_ns` has passed (or a signal
    /// arrives). Returns at once if it already differs.
    #[inline]
    pub fn wait(&self, seen: u32, timeout_ns: u64) {
        let ts = libc::timespec {
            tv_sec: (timeout_ns / 1_000_000_000) as libc::time_t,
            tv_nsec: (timeout_ns % 1_000_000_000) as libc::c_long,
        };
        // SAFETY: FUTEX_WAIT on a valid shared word with a valid relative timeout.
        unsafe {
            libc::syscall(libc::SYS_futex, self.word, libc::FUTEX_WAIT, seen, &ts);
        }
    }
}

impl Drop for Wake {
    fn drop(&mut self) {
        // SAFETY: unmaps exactly the mapping made in `open`.
        unsafe { libc::munmap(self.word as *mut libc::c_void, SIZE) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_published_futex_numbers_are_this_hosts() {
        let arch = std::env::consts::ARCH;
        let nr = SYS_FUTEX.iter().find(|(a, _)| *a == arch).map(|&(_, n)| n);
        assert_eq!(
            nr,
            Some(libc::SYS_futex),
            "SYS_FUTEX has no entry for {arch}"
        );
        let s = spec();
        assert_eq!(
            s.futex_wake_op, 1,
            "a private futex would not wake another process"
        );
        assert_eq!(s.futex_wait_op, 0);
    }
}
