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

use crate::error::Error;

use super::topics::{Topic, resource_prefix};

/// The file suffix of a wake counter.
pub const SUFFIX: &str = ".wake";

/// Where the wake counter of `topic` in run `run_id` lives.
pub fn path(run_id: &str, topic: Topic) -> std::path::PathBuf {
    std::path::Path::new("/dev/shm").join(format!(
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
        file.set_len(4).map_err(|e| failed("size", e))?;
        // SAFETY: a fresh shared mapping of the file's first 4 bytes; checked for failure.
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                4,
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
                i32::MAX,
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
        unsafe { libc::munmap(self.word as *mut libc::c_void, 4) };
    }
}
