//! The bridge's checks on a remote gain set, as a pure function of the bytes and what has been
//! seen: no I/O, so every refusal is tested without a network. What passes becomes the same
//! [`GainsMsg`] a local push sends, and the controller validates it exactly as it would one.

use std::collections::BTreeMap;

use obsloop_runtime::msg::GainsMsg;

use super::auth::{PeerKeys, verify};
use super::wire::{GainSetBody, Refusal, RefusalReason, SignedGains};

/// Accepts signed gain sets for one run from its listed peers, each version at most once.
#[derive(Debug)]
pub struct GainGate {
    run_id: String,
    peers: PeerKeys,
    /// The highest version handed on by this gate.
    highest: u64,
    refused: BTreeMap<&'static str, u64>,
    accepted: u64,
}

impl GainGate {
    pub fn new(run_id: &str, peers: PeerKeys) -> Self {
        Self {
            run_id: run_id.into(),
            peers,
            highest: 0,
            refused: BTreeMap::new(),
            accepted: 0,
        }
    }

    /// Checks `payload`; `controller_max_seen` is the highest version the controller has seen
    /// (from its status board), so a version taken by a local push is refused here too.
    /// The accepted message's `t_pub_ns` is the sender's.
    pub fn admit(&mut self, payload: &[u8], controller_max_seen: u64) -> Result<GainsMsg, Refusal> {
        let r = self.check(payload, controller_max_seen);
        match &r {
            Ok(m) => {
                self.highest = m.version;
                self.accepted += 1;
            }
            Err(refusal) => *self.refused.entry(refusal.reason.as_str()).or_default() += 1,
        }
        r
    }

    fn check(&self, payload: &[u8], max_seen: u64) -> Result<GainsMsg, Refusal> {
        let refuse = |peer: &str, version, reason, detail: String| Refusal {
            peer: peer.into(),
            version,
            reason,
            detail,
        };
        let signed: SignedGains = serde_json::from_slice(payload)
            .map_err(|e| refuse("", None, RefusalReason::Malformed, e.to_string()))?;
        let peer = signed.peer.as_str();
        let key = self.peers.key(peer).ok_or_else(|| {
            let d = format!("peer `{peer}` is not in the bridge's accept list");
            refuse(peer, None, RefusalReason::UnknownPeer, d)
        })?;
        if !verify(key, signed.body.as_bytes(), &signed.mac) {
            let d = format!("MAC does not match the body under `{peer}`'s key");
            return Err(refuse(peer, None, RefusalReason::BadSignature, d));
        }
        // Only a verified body is parsed further: an outsider learns nothing from the reasons.
        let body: GainSetBody = serde_json::from_str(&signed.body)
            .map_err(|e| refuse(peer, None, RefusalReason::Malformed, e.to_string()))?;
        let v = Some(body.version);
        if body.run_id != self.run_id {
            let d = format!(
                "signed for run `{}`, this is `{}`",
                body.run_id, self.run_id
            );
            return Err(refuse(peer, v, RefusalReason::WrongRun, d));
        }
        let floor = self.highest.max(max_seen);
        if body.version <= floor {
            let d = format!(
                "version {} is not above {floor}, the highest seen",
                body.version
            );
            return Err(refuse(peer, v, RefusalReason::StaleVersion, d));
        }
        let lists = [&body.k1[..], &body.k2[..], &body.k3[..], &body.k4[..]];
        if lists.iter().any(|l| l.len() != lists[0].len()) {
            let d = "k1..k4 must have one value per input each".to_string();
            return Err(refuse(peer, v, RefusalReason::BadShape, d));
        }
        let mut msg = GainsMsg::from_lists(body.version, lists)
            .map_err(|e| refuse(peer, v, RefusalReason::BadShape, e.to_string()))?;
        msg.t_pub_ns = body.t_pub_ns;
        Ok(msg)
    }

    /// Refusals so far, by reason name.
    pub fn refused(&self) -> &BTreeMap<&'static str, u64> {
        &self.refused
    }

    pub fn accepted(&self) -> u64 {
        self.accepted
    }
}
