//! One module per subcommand. Each parses its arguments, calls the library, and prints.

pub mod evaluate;
pub mod figures;
pub mod gains;
pub mod optimise;
pub mod reproduce;
pub mod run;
pub mod simulate;

use obsloop::scenario::ScenarioError;

/// A failed command: bad input exits 2, anything else 1.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    #[error("{0}")]
    Input(String),
    #[error("{0}")]
    Failed(String),
}

impl CliError {
    pub fn exit_code(&self) -> u8 {
        match self {
            Self::Input(_) => 2,
            Self::Failed(_) => 1,
        }
    }
}

impl From<ScenarioError> for CliError {
    fn from(e: ScenarioError) -> Self {
        Self::Input(format!("scenario: {e}"))
    }
}

/// Prints `value` as pretty JSON on stdout.
pub fn print_json(value: &serde_json::Value) {
    println!(
        "{}",
        serde_json::to_string_pretty(value).unwrap_or_default()
    );
}
