//! The one error type of the commands and the services: bad input exits 2, anything else 1.

use crate::scenario::ScenarioError;

/// A command's or service's failure, by whose fault.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Bad input: an argument, a scenario field, a gain set. The message names it.
    #[error("{0}")]
    Input(String),
    /// Anything else that went wrong at run time.
    #[error("{0}")]
    Failed(String),
}

impl Error {
    /// The process exit code: 2 for [`Error::Input`], 1 for [`Error::Failed`].
    pub fn exit_code(&self) -> u8 {
        match self {
            Self::Input(_) => 2,
            Self::Failed(_) => 1,
        }
    }

    /// Maps any `Debug` error (iceoryx2's) to a run-time failure that says what was being done.
    pub fn failed<E: core::fmt::Debug>(what: &'static str) -> impl FnOnce(E) -> Error {
        move |e| Error::Failed(format!("{what}: {e:?}"))
    }
}

impl From<ScenarioError> for Error {
    fn from(e: ScenarioError) -> Self {
        Self::Input(format!("scenario: {e}"))
    }
}
