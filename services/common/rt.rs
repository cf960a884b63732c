//! Core pinning and SCHED_FIFO + mlockall, each with a plain fallback.

/// Pins the calling process to `core`; false if that core does not exist or pinning failed.
///
/// The core is named directly rather than looked up in `core_affinity::get_core_ids()`, which
/// lists only the cores of the *inherited* mask (a parent started under `taskset` would
/// otherwise make every other core unreachable).
pub fn pin(core: usize) -> bool {
    core < num_cores() && core_affinity::set_for_current(core_affinity::CoreId { id: core })
}

/// Online cores of the machine (not of the inherited affinity mask).
pub fn num_cores() -> usize {
    // SAFETY: sysconf with a constant name.
    let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    if n > 0 { n as usize } else { 1 }
}

/// SCHED_FIFO at `priority` and all memory locked. On failure the process keeps SCHED_OTHER
/// and the error says why.
pub fn go_realtime(priority: i32) -> Result<(), String> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pid 0 is the calling thread; `param` outlives the call.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
        return Err(format!(
            "SCHED_FIFO refused: {}",
            std::io::Error::last_os_error()
        ));
    }
    // SAFETY: flags only.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
        return Err(format!(
            "mlockall refused: {}",
            std::io::Error::last_os_error()
        ));
    }
    Ok(())
}
