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

/// A failed command: bad input exits 2, anything else 1 (the library's one error type).
pub use obsloop::Error as CliError;

/// Prints `value` as pretty JSON on stdout.
pub fn print_json(value: &impl serde::Serialize) {
    println!(
        "{}",
        serde_json::to_string_pretty(value).unwrap_or_default()
    );
}
