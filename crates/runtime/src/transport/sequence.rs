//! Sequence bookkeeping of one input ([`SeqCheck`]), kept by its port ([`crate::transport::ports::Input`])
//! for every sample it hands out: a stage, the recorder and the tests read the same counts.

/// Sequence bookkeeping of one input: gaps are lost samples, steps back are out of order (a
/// repeat of the sequence number just seen is also a duplicate).
#[derive(Debug, Default, Clone, Copy)]
pub struct SeqCheck {
    expected: Option<u64>,
    /// Sequence numbers skipped: lost samples.
    pub lost: u64,
    /// Samples whose sequence number was below the one expected.
    pub out_of_order: u64,
    /// Of `out_of_order`, repeats of the sequence number just seen.
    pub duplicates: u64,
    /// Samples seen.
    pub received: u64,
}

impl SeqCheck {
    /// Counts one input with sequence number `seq`.
    #[inline]
    pub fn see(&mut self, seq: u64) {
        match self.expected {
            Some(e) if seq > e => self.lost += seq - e,
            Some(e) if seq < e => {
                self.out_of_order += 1;
                self.duplicates += u64::from(seq + 1 == e);
            }
            _ => {}
        }
        // A step back leaves the expectation where it was: the next in-order sample is in order.
        self.expected = Some(self.expected.map_or(seq + 1, |e| e.max(seq + 1)));
        self.received += 1;
    }

    /// Counts one input: by its sequence number where it has one (the loop's payloads), else
    /// only as received.
    #[inline]
    pub fn count(&mut self, seq: Option<u64>) {
        match seq {
            Some(seq) => self.see(seq),
            None => self.received += 1,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::SeqCheck;

    #[test]
    fn gaps_steps_back_and_repeats_are_told_apart() {
        // 4 → 4 is a repeat, 2 a step back; 5 is in order again after both.
        let mut s = SeqCheck::default();
        for seq in [0, 1, 4, 4, 2, 5] {
            s.see(seq);
        }
        assert_eq!(
            (s.received, s.lost, s.out_of_order, s.duplicates),
            (6, 2, 2, 1)
        );
        s.count(None);
        assert_eq!((s.received, s.lost), (7, 2));
    }
}
