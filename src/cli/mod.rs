//! One module per subcommand. Each parses its arguments, calls the library, and prints.

#[cfg(feature = "zenoh")]
pub mod bridge;
pub mod evaluate;
#[cfg(feature = "runtime")]
pub mod export;
pub mod figures;
#[cfg(feature = "runtime")]
pub mod gains;
pub mod optimise;
#[cfg(feature = "runtime")]
pub mod plot;
#[cfg(feature = "runtime")]
pub mod replay;
pub mod reproduce;
#[cfg(feature = "runtime")]
pub mod run;
#[cfg(feature = "runtime")]
pub mod schema;
pub mod simulate;
#[cfg(feature = "runtime")]
pub mod top;
#[cfg(feature = "runtime")]
pub mod verdict;

use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
use obsloop::names::Named;

/// A failed command: bad input exits 2, anything else 1 (the library's one error type).
pub use obsloop::Error as CliError;

/// The argument parser of one set of names ([`Named`]): clap lists the names as the possible
/// values and accepts the aliases, while the names themselves stay in the core (which has no
/// clap).
pub fn named<T: Named + Send + Sync>() -> impl clap::builder::TypedValueParser<Value = T> {
    let values = T::ALL
        .iter()
        .map(|v| PossibleValue::new(v.name()).aliases(v.aliases().iter().copied()));
    PossibleValuesParser::new(values).try_map(|s| T::parse_name(&s))
}

/// Prints `value` as pretty JSON on stdout.
pub fn print_json(value: &impl serde::Serialize) {
    println!(
        "{}",
        serde_json::to_string_pretty(value).unwrap_or_default()
    );
}
