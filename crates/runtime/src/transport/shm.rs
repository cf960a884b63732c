//! Clean-up of shared memory: what dead nodes left, and what crashed runs left in `/dev/shm`.

use iceoryx2::config::Config;
use iceoryx2::node::Node;
use iceoryx2::prelude::{CallbackProgression, NodeState};

use crate::transport::pool_rc::Ipc;
use crate::wire::topics::{config, resource_prefix, validate_run_id};

/// Where iceoryx2 keeps its shared memory on Linux.
pub const SHM_DIR: &str = "/dev/shm";

/// Whether run `run_id` has shared memory on this machine. A `/dev/shm` that cannot be read is
/// not taken as proof that the run is gone (the node decides).
pub fn is_live(run_id: &str) -> bool {
    let dir = std::path::Path::new(SHM_DIR);
    std::fs::read_dir(dir).is_err() || run_files(dir, run_id).next().is_some()
}

/// [`is_live`], as an error naming the run when it is not. Asked before a node joins a run from
/// outside (`gains push`, the bridge): a node made for a run that is gone would only leave
/// iceoryx2's management segment behind.
pub fn require_live(run_id: &str) -> Result<(), obsloop_core::error::Error> {
    match is_live(run_id) {
        true => Ok(()),
        false => Err(obsloop_core::error::Error::Failed(format!(
            "no run `{run_id}` is live on this machine"
        ))),
    }
}

/// Removes what dead nodes of `config` left behind; returns how many were cleaned.
pub fn cleanup_dead_nodes(config: &Config) -> usize {
    let mut cleaned = 0;
    let _ = Node::<Ipc>::list(config, |state| {
        if let NodeState::<Ipc>::Dead(view) = state
            && view.try_remove_stale_resources().is_ok()
        {
            cleaned += 1;
        }
        CallbackProgression::Continue
    });
    cleaned
}

/// Whether any node of `config` is alive.
pub fn any_node_alive(config: &Config) -> bool {
    let mut alive = false;
    let _ = Node::<Ipc>::list(config, |state| {
        alive |= matches!(state, NodeState::Alive(_));
        CallbackProgression::Continue
    });
    alive
}

/// The run ids that have shared-memory files under `shm_dir` (`/dev/shm`).
pub fn runs_in(shm_dir: &std::path::Path) -> Vec<String> {
    let mut ids: Vec<String> = std::fs::read_dir(shm_dir)
        .map(|d| {
            d.flatten()
                .filter_map(|e| {
                    let name = e.file_name().to_string_lossy().into_owned();
                    let rest = name.strip_prefix("iox2_obsloop.")?;
                    let id = rest.split('.').next()?;
                    validate_run_id(id).is_ok().then(|| id.to_string())
                })
                .collect()
        })
        .unwrap_or_default();
    ids.sort();
    ids.dedup();
    ids
}

/// A run whose shared memory changed this recently may still be starting its first node.
const STARTING_UP: std::time::Duration = std::time::Duration::from_secs(10);

/// The run's files under `shm_dir` (none if it cannot be read).
pub fn run_files(
    shm_dir: &std::path::Path,
    run_id: &str,
) -> impl Iterator<Item = std::fs::DirEntry> {
    let prefix = resource_prefix(run_id);
    std::fs::read_dir(shm_dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter(move |e| e.file_name().to_string_lossy().starts_with(&prefix))
}

/// Whether any of the run's files under `shm_dir` was modified within `age`.
pub(crate) fn touched_within(
    shm_dir: &std::path::Path,
    run_id: &str,
    age: std::time::Duration,
) -> bool {
    run_files(shm_dir, run_id).any(|e| {
        e.metadata()
            .and_then(|m| m.modified())
            .ok()
            .and_then(|t| t.elapsed().ok())
            .is_none_or(|d| d < age)
    })
}

/// Clears what crashed runs left: for every run in `/dev/shm` with no live node, dead nodes'
/// resources are removed and then the run's last management segment. Returns the run ids
/// cleared. A run with any live process, or touched in the last `STARTING_UP`, is left alone.
pub fn clear_crashed_runs() -> Vec<String> {
    let shm = std::path::Path::new(SHM_DIR);
    let mut cleared = Vec::new();
    for id in runs_in(shm) {
        let Ok(c) = config(&id) else { continue };
        if any_node_alive(&c) || touched_within(shm, &id, STARTING_UP) {
            continue;
        }
        cleanup_dead_nodes(&c);
        if !any_node_alive(&c) {
            remove_run_segments(shm, &id);
            cleared.push(id);
        }
    }
    cleared
}

/// Removes what a run whose processes have all exited leaves for good: iceoryx2's management
/// segment (one per resource prefix; ours names the run) and the wake counters.
pub fn remove_run_segments(shm_dir: &std::path::Path, run_id: &str) {
    for e in run_files(shm_dir, run_id) {
        let name = e.file_name().to_string_lossy().into_owned();
        if name.ends_with(".global_mgmt") || name.ends_with(crate::transport::wake::SUFFIX) {
            let _ = std::fs::remove_file(e.path());
        }
    }
}

/// Removes every file of a run that only this process used and whose nodes are gone (tests and
/// benchmarks that run iceoryx2 in-process).
pub fn remove_run_files(shm_dir: &std::path::Path, run_id: &str) {
    for e in run_files(shm_dir, run_id) {
        let _ = std::fs::remove_file(e.path());
    }
}
