//! Who may send gain sets: a TOML file of peers and their shared keys, the same file on both
//! ends (`[peers] name = "<base64 key>"`). The sender signs each gain set's body with
//! HMAC-SHA256 under its key; the bridge accepts a set only from a listed peer whose MAC checks.

use std::collections::BTreeMap;
use std::path::Path;

use base64::Engine;
use base64::engine::general_purpose::STANDARD as B64;
use hmac::{Hmac, Mac};
use sha2::Sha256;

use obsloop_core::error::Error;

/// Shortest key accepted: HMAC-SHA256's own block of security.
pub const MIN_KEY_BYTES: usize = 16;

/// The peers of a keys file, each with its key.
#[derive(Debug, Clone, Default)]
pub struct PeerKeys {
    keys: BTreeMap<String, Vec<u8>>,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct KeysFile {
    peers: BTreeMap<String, String>,
}

impl PeerKeys {
    /// Reads `path`; every key must be base64 of at least [`MIN_KEY_BYTES`] bytes.
    pub fn load(path: &Path) -> Result<Self, Error> {
        let name = path.display();
        let text = std::fs::read_to_string(path)
            .map_err(|e| Error::Input(format!("cannot read keys file {name}: {e}")))?;
        let file: KeysFile = toml::from_str(&text)
            .map_err(|e| Error::Input(format!("{name}: {}", e.to_string().trim_end())))?;
        let mut keys = BTreeMap::new();
        for (peer, b64) in file.peers {
            let key = B64
                .decode(b64.trim())
                .map_err(|e| Error::Input(format!("{name}: peers.{peer}: not base64: {e}")))?;
            if key.len() < MIN_KEY_BYTES {
                return Err(Error::Input(format!(
                    "{name}: peers.{peer}: key has {} bytes, at least {MIN_KEY_BYTES} needed",
                    key.len()
                )));
            }
            keys.insert(peer, key);
        }
        Ok(Self { keys })
    }

    pub fn key(&self, peer: &str) -> Option<&[u8]> {
        self.keys.get(peer).map(Vec::as_slice)
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }
}

/// HMAC-SHA256 of `body` under `key`, base64.
pub fn sign(key: &[u8], body: &[u8]) -> String {
    B64.encode(mac(key, body).finalize().into_bytes())
}

/// Whether `mac_b64` is `body`'s MAC under `key` (compared in constant time).
pub fn verify(key: &[u8], body: &[u8], mac_b64: &str) -> bool {
    B64.decode(mac_b64)
        .is_ok_and(|tag| mac(key, body).verify_slice(&tag).is_ok())
}

fn mac(key: &[u8], body: &[u8]) -> Hmac<Sha256> {
    // HMAC takes keys of any length.
    let mut m = <Hmac<Sha256> as Mac>::new_from_slice(key).expect("HMAC accepts any key length");
    m.update(body);
    m
}
