//! Preallocated replay buffer of transition rows (the wire's [`RowLayout`]): a received message is
//! inserted with one copy per contiguous run, and a minibatch is gathered column by column into the SAC
//! learner's batch buffers.

use prc_common::wire::RowLayout;
use rand::Rng;

use crate::algo::sac::SacBatch;

pub struct ReplayBuffer {
    data: Vec<f32>,
    layout: RowLayout,
    capacity: usize,
    len: usize,
    next: usize,
    /// Rows ever inserted (the replay log appends what is new since its last checkpoint).
    inserted: u64,
}

impl ReplayBuffer {
    pub fn new(layout: RowLayout, capacity: usize) -> Self {
        ReplayBuffer {
            data: vec![0.0; capacity * layout.stride()],
            layout,
            capacity,
            len: 0,
            next: 0,
            inserted: 0,
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn layout(&self) -> RowLayout {
        self.layout
    }

    /// Rows ever inserted, overwritten ones included.
    pub fn inserted(&self) -> u64 {
        self.inserted
    }

    /// The slot the next row goes to.
    pub fn next_slot(&self) -> usize {
        self.next
    }

    fn storage(&self) -> &[f32] {
        &self.data
    }

    /// The stored rows, slot order (a full ring's every slot).
    pub fn stored(&self) -> &[f32] {
        &self.data[..self.len * self.layout.stride()]
    }

    /// The newest `n` (≤ len) rows in insertion order, as at most two slices of the ring (no copy).
    pub fn newest_rows(&self, n: usize) -> [&[f32]; 2] {
        assert!(n <= self.len, "{n} rows asked of {}", self.len);
        let stride = self.layout.stride();
        let all = self.storage();
        let start = (self.next + self.capacity - n) % self.capacity;
        if start + n <= self.capacity {
            [&all[start * stride..(start + n) * stride], &[]]
        } else {
            let tail = self.capacity - start;
            [&all[start * stride..], &all[..(n - tail) * stride]]
        }
    }

    /// Refills an empty buffer from rows in insertion order so that it holds exactly what it held when
    /// those rows were its newest: row `i` of `n` goes to slot `next - n + i` (mod capacity).
    pub fn restore(&mut self, rows_data: &[f32], next: usize, inserted: u64) {
        let stride = self.layout.stride();
        let n = rows_data.len() / stride;
        assert!(n <= self.capacity && next < self.capacity && self.len == 0);
        self.next = (next + self.capacity - n) % self.capacity;
        self.insert(rows_data, n);
        debug_assert_eq!(self.next, next);
        self.inserted = inserted;
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Inserts `rows` rows from a row-major f32 slice (a received message, read in place).
    pub fn insert(&mut self, rows_data: &[f32], rows: usize) {
        let stride = self.layout.stride();
        debug_assert!(rows_data.len() >= rows * stride);
        let mut done = 0;
        while done < rows {
            let n = (rows - done).min(self.capacity - self.next);
            self.data[self.next * stride..(self.next + n) * stride]
                .copy_from_slice(&rows_data[done * stride..(done + n) * stride]);
            self.next = (self.next + n) % self.capacity;
            self.len = (self.len + n).min(self.capacity);
            done += n;
        }
        self.inserted += rows as u64;
    }

    /// Fills `out` (its `len` rows) with rows drawn uniformly with replacement.
    pub fn sample_into(&self, rng: &mut impl Rng, out: &mut SacBatch) {
        let l = &self.layout;
        let stride = l.stride();
        let (o, a) = (l.obs_dim, l.act_dim);
        for i in 0..out.len {
            let row = &self.data[rng.random_range(0..self.len) * stride..][..stride];
            out.obs[i * o..(i + 1) * o].copy_from_slice(&row[l.obs()..l.obs() + o]);
            out.actions[i * a..(i + 1) * a].copy_from_slice(&row[l.action()..l.action() + a]);
            out.rewards[i] = row[l.reward()];
            out.next_obs[i * o..(i + 1) * o].copy_from_slice(&row[l.next_obs()..l.next_obs() + o]);
            out.terminated[i] = row[l.terminated()];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inserts_wrap_and_samples_come_from_stored_rows() {
        let layout = RowLayout::new(1, 1);
        let stride = layout.stride();
        let mut rb = ReplayBuffer::new(layout, 5);
        let rows: Vec<f32> = (0..7).flat_map(|i| vec![i as f32; stride]).collect();
        rb.insert(&rows[..3 * stride], 3);
        rb.insert(&rows[3 * stride..], 4);
        assert_eq!(rb.len(), 5);
        // Rows 0 and 1 were overwritten by 5 and 6.
        let stored: Vec<f32> = rb.data.iter().step_by(stride).copied().collect();
        assert_eq!(stored, vec![5.0, 6.0, 2.0, 3.0, 4.0]);
        let mut b = SacBatch::new(64, 1, 1);
        use rand::SeedableRng;
        rb.sample_into(&mut prc_common::rng::ChaCha12Rng::seed_from_u64(0), &mut b);
        assert!(b.obs.iter().all(|x| [2.0, 3.0, 4.0, 5.0, 6.0].contains(x)));
        assert_eq!(b.obs, b.actions, "columns of one row stay together");
        assert_eq!(b.obs, b.next_obs);
        let distinct: std::collections::BTreeSet<i32> = b.obs.iter().map(|&x| x as i32).collect();
        assert_eq!(distinct.len(), 5, "every stored row is drawn");
        #[cfg(feature = "reference")]
        {
            let _rng = crate::torch_rng_lock();
            let t = crate::algo::reference::sac::sample(rb.stored(), layout, 64);
            let obs: Vec<f32> = Vec::try_from(t.obs.squeeze_dim(1)).unwrap();
            assert!(obs.iter().all(|x| [2.0, 3.0, 4.0, 5.0, 6.0].contains(x)));
        }
        assert_eq!(rb.inserted(), 7);
        let [a, b] = rb.newest_rows(4);
        let newest: Vec<f32> = a.iter().chain(b).step_by(stride).copied().collect();
        assert_eq!(
            newest,
            vec![3.0, 4.0, 5.0, 6.0],
            "in insertion order across the wrap"
        );
    }

    #[test]
    fn a_restored_buffer_holds_the_same_rows_in_the_same_slots() {
        let layout = RowLayout::new(1, 1);
        let stride = layout.stride();
        let mut rb = ReplayBuffer::new(layout, 5);
        let rows: Vec<f32> = (0..8).flat_map(|i| vec![i as f32; stride]).collect();
        rb.insert(&rows, 8);
        let [a, b] = rb.newest_rows(5);
        let saved: Vec<f32> = a.iter().chain(b).copied().collect();
        let mut back = ReplayBuffer::new(layout, 5);
        back.restore(&saved, rb.next_slot(), rb.inserted());
        assert_eq!(back.len(), 5);
        assert_eq!((back.next_slot(), back.inserted()), (rb.next_slot(), 8));
        let slots =
            |r: &ReplayBuffer| -> Vec<f32> { r.data.iter().step_by(stride).copied().collect() };
        assert_eq!(slots(&back), slots(&rb));
        assert_eq!(slots(&back), vec![5.0, 6.0, 7.0, 3.0, 4.0]);
    }
}
