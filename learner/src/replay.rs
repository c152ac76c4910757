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
        }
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
    }
}
