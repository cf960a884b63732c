//! Why a topic could not be named, opened or written: the runtime's transport error, below
//! every module that names, opens or fills a topic.

use core::fmt::Debug;

/// The message vectors' capacity (`crate::wire::msg::MAX_DIM`), named from its source so that the
/// messages can use this error.
const MAX_DIM: usize = obsloop_core::dims::MAX_RUN_DIM;

/// Longest run id: it becomes part of every shared-memory file name.
pub const MAX_RUN_ID_LEN: usize = 48;

/// Why a topic could not be named, opened or written.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error(
        "run id `{0}` must be 1..={MAX_RUN_ID_LEN} characters of [A-Za-z0-9_-], starting with a letter or digit"
    )]
    /// The run id is not a valid name.
    RunId(String),
    /// A vector longer than a message's `MAX_DIM` slots.
    #[error("a message carries at most {MAX_DIM} values, got {0}")]
    TooLong(usize),
    /// An iceoryx2 call failed.
    #[error("iceoryx2 {what}: {message}")]
    Ipc {
        /// What was being done.
        what: String,
        /// iceoryx2's error.
        message: String,
    },
}

/// An iceoryx2 error, as a [`TransportError::Ipc`] of doing `what`.
pub(crate) fn ipc<E: Debug>(what: impl Into<String>) -> impl FnOnce(E) -> TransportError {
    move |e| TransportError::Ipc {
        what: what.into(),
        message: format!("{e:?}"),
    }
}
