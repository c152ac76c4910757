//! Exact transition accounting per actor incarnation.
//!
//! An incarnation's rows are *written* by the actor (its header's running count, and the progress file it
//! leaves behind when it dies) and *received* here. `lost` is the sum over incarnations of written less
//! received: rows dropped between messages of a live actor (a gap in its running count) and, once an
//! incarnation is closed with its progress file, the rows that died with it. A message of a closed
//! incarnation that still arrives is delivered data: it is kept and no longer counted as lost. Nothing is
//! counted twice, because every count is a maximum or a sum over distinct messages.

/// One actor incarnation's counts.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Entry {
    actor: usize,
    incarnation: u32,
    /// The largest count of rows written that this incarnation has reported.
    written: u64,
    received: u64,
    closed: bool,
}

#[derive(Default, Debug)]
pub struct Ledger {
    entries: Vec<Entry>,
    /// Lost before this process took over (a resumed run's checkpoint).
    earlier: u64,
}

impl Ledger {
    pub fn with_earlier_loss(lost: u64) -> Self {
        Ledger {
            entries: vec![],
            earlier: lost,
        }
    }

    fn entry(&mut self, actor: usize, incarnation: u32) -> &mut Entry {
        let i = match self
            .entries
            .iter()
            .position(|e| e.actor == actor && e.incarnation == incarnation)
        {
            Some(i) => i,
            None => {
                self.entries.push(Entry {
                    actor,
                    incarnation,
                    written: 0,
                    received: 0,
                    closed: false,
                });
                self.entries.len() - 1
            }
        };
        &mut self.entries[i]
    }

    /// A message of `rows` rows whose header says the incarnation had written `written_after` rows in all
    /// once it was sent.
    pub fn on_message(&mut self, actor: usize, incarnation: u32, rows: u64, written_after: u64) {
        let e = self.entry(actor, incarnation);
        e.received += rows;
        e.written = e.written.max(written_after).max(e.received);
    }

    /// The incarnation is gone; its progress file says it wrote `written` rows in all (`None`: it left no
    /// file, so it wrote nothing beyond what its messages said). Closing twice changes nothing.
    pub fn close(&mut self, actor: usize, incarnation: u32, written: Option<u64>) {
        let e = self.entry(actor, incarnation);
        if let Some(w) = written {
            e.written = e.written.max(w);
        }
        e.closed = true;
    }

    pub fn is_closed(&self, actor: usize, incarnation: u32) -> bool {
        self.entries
            .iter()
            .any(|e| e.actor == actor && e.incarnation == incarnation && e.closed)
    }

    /// Rows written and never received, all incarnations together (and the run before a resume).
    pub fn lost(&self) -> u64 {
        self.earlier
            + self
                .entries
                .iter()
                .map(|e| e.written.saturating_sub(e.received))
                .sum::<u64>()
    }

    /// Rows received from this actor id's incarnations other than `current`.
    pub fn received_before(&self, actor: usize, current: u32) -> u64 {
        self.entries
            .iter()
            .filter(|e| e.actor == actor && e.incarnation != current)
            .map(|e| e.received)
            .sum()
    }

    /// Per incarnation: (actor, incarnation, written, received, closed), for the run's summary.
    pub fn rows(&self) -> impl Iterator<Item = (usize, u32, u64, u64, bool)> + '_ {
        self.entries
            .iter()
            .map(|e| (e.actor, e.incarnation, e.written, e.received, e.closed))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_killed_actors_unsent_rows_are_lost_and_a_late_message_is_not() {
        let mut l = Ledger::default();
        // Actor 0, incarnation 7: three messages of 64 rows.
        for k in 1..=3 {
            l.on_message(0, 7, 64, 64 * k);
        }
        assert_eq!(l.lost(), 0);
        // Killed with message 4 sent (still queued) and 40 rows of message 5 written.
        l.close(0, 7, Some(64 * 4 + 40));
        assert_eq!(l.lost(), 104);
        // Message 4 arrives after the close: kept, and no longer lost.
        l.on_message(0, 7, 64, 64 * 4);
        assert_eq!(l.lost(), 40);
        // Its successor counts from zero; the predecessor's rows are its base.
        l.on_message(0, 9, 64, 64);
        assert_eq!(l.received_before(0, 9), 256);
        assert_eq!(l.received_before(0, 7), 64);
        assert_eq!(l.lost(), 40);
        // A second close (the supervisor and the hello both saw it go) changes nothing.
        l.close(0, 7, Some(64 * 4 + 40));
        assert_eq!(l.lost(), 40);
        assert!(l.is_closed(0, 7) && !l.is_closed(0, 9));
    }

    #[test]
    fn a_gap_in_a_live_actors_count_is_lost_exactly() {
        let mut l = Ledger::default();
        l.on_message(1, 3, 32, 32);
        // Two messages (64 rows) dropped in transport: the next header's count says so.
        l.on_message(1, 3, 32, 128);
        assert_eq!(l.lost(), 64);
        // A close without a progress file (died before writing more) keeps the count.
        l.close(1, 3, None);
        assert_eq!(l.lost(), 64);
        // A partial last message (stop) whose count equals the rows received adds nothing.
        l.on_message(2, 5, 10, 10);
        assert_eq!(l.lost(), 64);
        let rows: Vec<_> = l.rows().collect();
        assert_eq!(rows, vec![(1, 3, 128, 64, true), (2, 5, 10, 10, false)]);
    }
}
