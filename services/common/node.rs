//! One iceoryx2 node per process, under the run's configuration.

use iceoryx2::prelude::*;

use super::args::{ServiceError, failed};

/// Quiet iceoryx2 (its config-file warning) unless `IOX2_LOG_LEVEL` asks otherwise.
pub fn quiet_logs() {
    set_log_level_from_env_or(LogLevel::Error);
}

/// A node named `<name>` with signal handling left to [`super::signal`]; stale resources of
/// dead nodes of this run are removed first.
pub fn create(run_id: &str, name: &str) -> Result<Node<ipc::Service>, ServiceError> {
    quiet_logs();
    let config = obsloop::transport::config(run_id)?;
    cleanup_dead(&config);
    NodeBuilder::new()
        .name(&NodeName::new(name).map_err(failed("node name"))?)
        .config(&config)
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(failed("create node"))
}

/// Removes what dead nodes of this configuration left behind; returns how many were cleaned.
pub fn cleanup_dead(config: &Config) -> usize {
    let mut cleaned = 0;
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::<ipc::Service>::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            cleaned += 1;
        }
        CallbackProgression::Continue
    });
    cleaned
}
