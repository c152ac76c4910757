//! Preallocated replay buffer of transition rows (the wire's [`RowLayout`]), held in one tensor so that a
//! received message is inserted with one copy and a minibatch is gathered with one `index_select`.

use prc_common::wire::RowLayout;
use tch::{Device, Kind, Tensor};

pub struct ReplayBuffer {
    data: Tensor,
    layout: RowLayout,
    capacity: usize,
    len: usize,
    next: usize,
    /// Rows ever inserted (the replay log appends what is new since its last checkpoint).
    inserted: u64,
}

/// A minibatch, columns split out of the gathered rows.
pub struct Batch {
    pub obs: Tensor,
    pub actions: Tensor,
    pub rewards: Tensor,
    pub next_obs: Tensor,
    pub terminated: Tensor,
}

impl ReplayBuffer {
    pub fn new(layout: RowLayout, capacity: usize) -> Self {
        let data = Tensor::zeros(
            [capacity as i64, layout.stride() as i64],
            (Kind::Float, Device::Cpu),
        );
        ReplayBuffer {
            data,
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
        // SAFETY: `data` is a contiguous CPU f32 tensor of capacity × stride elements owned by self; the
        // slice borrows self, so no insert can write it meanwhile.
        unsafe {
            std::slice::from_raw_parts(
                self.data.data_ptr() as *const f32,
                self.capacity * self.layout.stride(),
            )
        }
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
            let src = &rows_data[done * stride..(done + n) * stride];
            // SAFETY: `src` outlives the copy below; the blob tensor is dropped right after it.
            let view = unsafe {
                Tensor::from_blob(
                    src.as_ptr() as *const u8,
                    &[n as i64, stride as i64],
                    &[],
                    Kind::Float,
                    Device::Cpu,
                )
            };
            self.data.narrow(0, self.next as i64, n as i64).copy_(&view);
            self.next = (self.next + n) % self.capacity;
            self.len = (self.len + n).min(self.capacity);
            done += n;
        }
        self.inserted += rows as u64;
    }

    /// `batch` rows drawn uniformly with replacement.
    pub fn sample(&self, batch: usize) -> Batch {
        let idx = Tensor::randint(self.len as i64, [batch as i64], (Kind::Int64, Device::Cpu));
        let rows = self.data.index_select(0, &idx);
        let l = &self.layout;
        let col = |start: usize, n: usize| rows.narrow(1, start as i64, n as i64);
        Batch {
            obs: col(l.obs(), l.obs_dim),
            actions: col(l.action(), l.act_dim),
            rewards: col(l.reward(), 1).squeeze_dim(1),
            next_obs: col(l.next_obs(), l.obs_dim),
            terminated: col(l.terminated(), 1).squeeze_dim(1),
        }
    }

    /// The stored rows (for checkpoints): (data, len, next).
    pub fn parts(&self) -> (&Tensor, usize, usize) {
        (&self.data, self.len, self.next)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inserts_wrap_and_samples_come_from_stored_rows() {
        let _rng = crate::torch_rng_lock();
        let layout = RowLayout::new(1, 1);
        let stride = layout.stride();
        let mut rb = ReplayBuffer::new(layout, 5);
        let rows: Vec<f32> = (0..7).flat_map(|i| vec![i as f32; stride]).collect();
        rb.insert(&rows[..3 * stride], 3);
        rb.insert(&rows[3 * stride..], 4);
        assert_eq!(rb.len(), 5);
        // Rows 0 and 1 were overwritten by 5 and 6.
        let stored: Vec<f32> = Vec::try_from(rb.data.select(1, 0)).unwrap();
        assert_eq!(stored, vec![5.0, 6.0, 2.0, 3.0, 4.0]);
        let b = rb.sample(64);
        let obs: Vec<f32> = Vec::try_from(b.obs.squeeze_dim(1)).unwrap();
        assert!(obs.iter().all(|x| [2.0, 3.0, 4.0, 5.0, 6.0].contains(x)));
        let acts: Vec<f32> = Vec::try_from(b.actions.squeeze_dim(1)).unwrap();
        assert_eq!(obs, acts, "columns of one row stay together");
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
        let _rng = crate::torch_rng_lock();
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
        let slots = |r: &ReplayBuffer| -> Vec<f32> { Vec::try_from(r.data.select(1, 0)).unwrap() };
        assert_eq!(slots(&back), slots(&rb));
        assert_eq!(slots(&back), vec![5.0, 6.0, 7.0, 3.0, 4.0]);
    }
}
