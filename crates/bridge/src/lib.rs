//! Beyond one host: a run's low-rate topics over Zenoh (feature `zenoh`).
//!
//! The loop's own hops (state, measurement, control, and the estimate at loop rate) stay in
//! shared memory. What may cross hosts is what a person or a remote optimiser needs: gain sets in,
//! gain status and a decimated estimate out. `obsloop bridge` runs next to the loop and is the only
//! process that touches both sides; it is never on the loop's path, so a slow or absent far side
//! costs the loop nothing.
//!
//! - [`wire`]: the serde messages on the Zenoh side and their key expressions.
//! - [`auth`]: per-peer shared keys; a gain set is signed with HMAC-SHA256 by its sender.
//! - [`gate`]: what a remote gain set must pass before the bridge hands it to the controller.
//! - [`session`]: a Zenoh session from `--zenoh` (an endpoint or a config file).
//! - [`relay`]: the bridge's poll loop; [`remote`]: the far ends (push, watch).

pub mod auth;
pub mod gate;
pub mod relay;
pub mod remote;
pub mod session;
pub mod wire;
