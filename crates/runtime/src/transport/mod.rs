//! Over iceoryx2: the typed ports ([`ports`]: the only code that touches iceoryx2's ports), the
//! allocation-free service type ([`pool_rc`]), the `event` wake counter ([`wake`]), nodes
//! ([`node`]), shared-memory clean-up ([`shm`]), the gain-outcome board ([`gain_status`]) and
//! the one gains client ([`gains_client`]).

pub mod gain_status;
pub mod gains_client;
pub mod node;
pub mod pool_rc;
pub mod ports;
pub mod sequence;
pub mod shm;
pub mod wake;
