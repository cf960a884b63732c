//! One iceoryx2 node per process, under the run's configuration.

use iceoryx2::prelude::*;
use obsloop_core::error::Error;

use crate::transport::pool_rc::Ipc;

/// Quiet iceoryx2 (its config-file warning) unless `IOX2_LOG_LEVEL` asks otherwise.
pub fn quiet_logs() {
    set_log_level_from_env_or(LogLevel::Error);
}

/// A node named `<name>` with signal handling left to [`crate::sys::signal`]; stale resources of
/// dead nodes of this run are removed first.
pub fn create(run_id: &str, name: &str) -> Result<Node<Ipc>, Error> {
    quiet_logs();
    let config = crate::wire::topics::config(run_id)?;
    crate::transport::shm::cleanup_dead_nodes(&config);
    NodeBuilder::new()
        .name(&NodeName::new(name).map_err(Error::failed("node name"))?)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Ipc>()
        .map_err(Error::failed("create node"))
}
