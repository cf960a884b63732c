//! The `gain_status` blackboard: the controller keeps the outcome of the latest gain set
//! (accepted or refused, and why) where anyone can read it at any time without the controller
//! doing anything.

use iceoryx2::node::Node;
use iceoryx2::port::writer::{EntryHandleMut, Writer};
use iceoryx2::service::Service;
use iceoryx2::service::port_factory::blackboard::PortFactory as BoardFactory;

use obsloop_core::error::Error;

use crate::transport::pool_rc::Ipc;
use std::time::Duration;

use crate::sys::poll::poll_for;
use crate::transport::shm::cleanup_dead_nodes;
use crate::wire::msg::GainStatusMsg;
use crate::wire::topics::{Topic, TransportError, ipc, service_name};

/// The key of the one entry on the `gain_status` blackboard.
pub const STATUS_KEY: u64 = 0;

/// The version a push takes by default: one above `max_seen`, the highest the run's
/// controller has seen. Past `u64::MAX` there is none (`gains push --version` refuses it).
pub fn next_version(run_id: &str, max_seen: u64) -> Result<u64, Error> {
    max_seen.checked_add(1).ok_or_else(|| {
        Error::Failed(format!(
            "run `{run_id}` has seen gain version {max_seen}, which no gain set can exceed"
        ))
    })
}

/// Creates the `gain_status` blackboard (the controller does, once per run).
pub fn create_gain_status<S: Service>(
    node: &Node<S>,
    run_id: &str,
) -> Result<BoardFactory<S, u64>, TransportError> {
    let name = Topic::GainStatus.service_name(run_id);
    node.service_builder(&service_name(&name)?)
        .blackboard_creator::<u64>()
        .max_readers(8)
        .max_nodes(16)
        .add::<GainStatusMsg>(STATUS_KEY, GainStatusMsg::default())
        .create()
        .map_err(ipc(format!("create {name}")))
}

/// The controller's view of `gain_status`: created, or, when a restarted controller finds the
/// board still held open by a reader (the optimiser), opened. Either way the writer slot is free:
/// dead-node cleanup released the dead controller's.
pub fn create_or_open_gain_status<S: Service>(
    node: &Node<S>,
    run_id: &str,
) -> Result<BoardFactory<S, u64>, TransportError> {
    create_gain_status(node, run_id).or_else(|created| {
        open_gain_status(node, run_id).map_err(|opened| TransportError::Ipc {
            what: Topic::GainStatus.service_name(run_id),
            message: format!("neither created ({created}) nor opened ({opened})"),
        })
    })
}

/// The controller's latest gain status, read without keeping the board open: only the
/// controller holds `gain_status` for long, so when it dies the board goes with it and a
/// restarted controller can create a fresh one (iceoryx2 0.10 never frees the entry's writer
/// slot of a writer killed with SIGKILL).
pub fn read_gain_status<S: Service>(
    node: &Node<S>,
    run_id: &str,
) -> Result<GainStatusMsg, TransportError> {
    let board = open_gain_status(node, run_id)?;
    let reader = board
        .reader_builder()
        .create()
        .map_err(ipc("gain status reader"))?;
    let entry = reader
        .entry::<GainStatusMsg>(&STATUS_KEY)
        .map_err(ipc("gain status entry"))?;
    Ok(*entry.get())
}

/// Opens the `gain_status` blackboard; fails while no controller of the run has created it.
pub fn open_gain_status<S: Service>(
    node: &Node<S>,
    run_id: &str,
) -> Result<BoardFactory<S, u64>, TransportError> {
    let name = Topic::GainStatus.service_name(run_id);
    node.service_builder(&service_name(&name)?)
        .blackboard_opener::<u64>()
        .max_readers(8)
        .max_nodes(16)
        .open()
        .map_err(ipc(format!("open {name}")))
}

/// How long a restarted controller waits for a dead predecessor's board to go away.
const BOARD_WAIT: Duration = Duration::from_secs(2);

/// The `gain_status` board with this process as its one writer (the controller).
pub struct StatusBoard {
    // Field order is drop order: the entry handle before its writer before the service.
    entry: EntryHandleMut<Ipc, u64, GainStatusMsg>,
    _writer: Writer<Ipc, u64>,
    _board: BoardFactory<Ipc, u64>,
}

impl StatusBoard {
    /// A predecessor killed with SIGKILL keeps the entry's writer slot taken for as long as the
    /// board exists; the board goes away once no reader holds it (readers only open it for a
    /// read), so this retries until then.
    pub fn create(node: &Node<Ipc>, run_id: &str) -> Result<Self, Error> {
        let mut last = None;
        let board = poll_for(BOARD_WAIT, Duration::from_millis(10), || {
            let attempt = (|| {
                let board = create_or_open_gain_status(node, run_id)?;
                let writer = board
                    .writer_builder()
                    .create()
                    .map_err(Error::failed("gain status writer"))?;
                let entry = writer
                    .entry::<GainStatusMsg>(&STATUS_KEY)
                    .map_err(Error::failed("gain status entry"))?;
                Ok::<_, Error>(Self {
                    entry,
                    _writer: writer,
                    _board: board,
                })
            })();
            attempt
                .map_err(|e| {
                    cleanup_dead_nodes(node.config());
                    last = Some(e);
                })
                .ok()
        });
        board.ok_or_else(|| last.unwrap_or_else(|| Error::Failed("gain status board".into())))
    }

    /// Replaces the board's entry (no allocation).
    #[inline]
    pub fn post(&self, st: GainStatusMsg) {
        self.entry.update_with_copy(st);
    }
}
