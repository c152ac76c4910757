//! Where a resumed lockstep SAC run's actors stand: for each actor, the rows it had stepped when the
//! checkpoint was taken (its base steps) and, for each of its env copies, how many episodes it had
//! finished and the rows of the episode it was in. The learner writes one file per actor from its
//! replay buffer before the actors start (`RUN/actors/resume-ID.safetensors`); a resumed actor replays
//! them (`prc-actor`: the resets, the episode's actions, its generator's draws) and so stands exactly
//! where the uninterrupted run's actor stood: the resumed run makes the same rows.

use std::path::{Path, PathBuf};

use crate::NetError;
use crate::nets::file::TensorFile;
use crate::output::Existing;
use crate::wire::{RowLayout, lockstep_rows_of};

/// One env copy's place.
#[derive(Clone, Debug, PartialEq)]
pub struct EnvResume {
    /// Episodes the copy finished (each followed by a reset).
    pub resets: u64,
    /// The rows of its current episode, in order (n × stride).
    pub rows: Vec<f32>,
}

impl EnvResume {
    /// The copy's next row, in order: an episode's end counts a reset and clears the episode,
    /// any other row joins it.
    pub fn take(&mut self, row: &[f32], layout: RowLayout) {
        if row[layout.terminated()] > 0.5 || row[layout.truncated()] > 0.5 {
            self.resets += 1;
            self.rows.clear();
        } else {
            self.rows.extend_from_slice(row);
        }
    }
}

/// One actor's place.
#[derive(Clone, Debug, PartialEq)]
pub struct ActorResume {
    /// Rows of this actor id before the resume (the status's base steps).
    pub base_steps: u64,
    pub stride: usize,
    pub envs: Vec<EnvResume>,
}

impl ActorResume {
    pub fn path(run_dir: &Path, actor: u32) -> PathBuf {
        run_dir
            .join("actors")
            .join(format!("resume-{actor}.safetensors"))
    }

    /// Every actor's place after the first `rows.len() / stride` rows of lockstep's order (vector steps
    /// round-robin by actor id): None when they end inside an actor's vector step.
    pub fn from_rows(
        rows: &[&[f32]],
        layout: RowLayout,
        actors: usize,
        envs: usize,
    ) -> Option<Vec<ActorResume>> {
        let stride = layout.stride();
        let total: usize = rows.iter().map(|r| r.len() / stride).sum();
        let mut out: Vec<ActorResume> = (0..actors)
            .map(|a| ActorResume {
                base_steps: lockstep_rows_of(total as u64, a as u64, actors as u64, envs as u64),
                stride,
                envs: vec![
                    EnvResume {
                        resets: 0,
                        rows: vec![],
                    };
                    envs
                ],
            })
            .collect();
        if out
            .iter()
            .any(|a| !a.base_steps.is_multiple_of(envs as u64))
        {
            return None;
        }
        for (r, row) in rows.iter().flat_map(|s| s.chunks_exact(stride)).enumerate() {
            out[(r / envs) % actors].envs[r % envs].take(row, layout);
        }
        Some(out)
    }

    /// Adds this place to `file` under `prefix`: the metadata `PREFIXbase_steps` and `PREFIXresets`,
    /// and one tensor `PREFIXenvI.rows` per env copy.
    fn push(&self, file: &mut TensorFile, prefix: &str) {
        let resets: Vec<String> = self.envs.iter().map(|e| e.resets.to_string()).collect();
        file.metadata
            .insert(format!("{prefix}base_steps"), self.base_steps.to_string());
        file.metadata
            .insert(format!("{prefix}resets"), resets.join(","));
        for (i, e) in self.envs.iter().enumerate() {
            file.tensors.push((
                format!("{prefix}env{i}.rows"),
                vec![e.rows.len() / self.stride, self.stride],
                e.rows.clone(),
            ));
        }
    }

    /// The place [`ActorResume::push`] added under `prefix`, its rows of `stride` values.
    fn read(
        file: &TensorFile,
        path: &Path,
        prefix: &str,
        stride: usize,
    ) -> Result<ActorResume, NetError> {
        let bad = |reason: String| NetError::Metadata {
            path: path.to_path_buf(),
            reason,
        };
        let key = |k: &str| format!("{prefix}{k}");
        let base_steps = file
            .require(path, &key("base_steps"))?
            .parse()
            .map_err(|e| bad(format!("{}: {e}", key("base_steps"))))?;
        let resets: Vec<u64> = file
            .require(path, &key("resets"))?
            .split(',')
            .map(|x| {
                x.parse()
                    .map_err(|e| bad(format!("{}: {e}", key("resets"))))
            })
            .collect::<Result<_, _>>()?;
        let mut envs = vec![];
        for (i, &resets) in resets.iter().enumerate() {
            let name = key(&format!("env{i}.rows"));
            let (shape, rows) = file
                .tensor(&name)
                .ok_or_else(|| bad(format!("tensor {name} is missing")))?;
            if shape.len() != 2 || shape[1] != stride {
                return Err(bad(format!(
                    "{name} has shape {shape:?}, expected [n, {stride}]"
                )));
            }
            envs.push(EnvResume {
                resets,
                rows: rows.to_vec(),
            });
        }
        Ok(ActorResume {
            base_steps,
            stride,
            envs,
        })
    }

    /// Writes the place to its own file (a resumed actor reads it).
    pub fn save(&self, path: &Path) -> Result<(), NetError> {
        let mut file = TensorFile::default();
        self.push(&mut file, "prc.");
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| NetError::Write {
                path: path.to_path_buf(),
                reason: e.to_string(),
            })?;
        }
        file.save(path, Existing::Replace)
    }

    /// Reads a file written by [`ActorResume::save`] for rows of `stride` values.
    pub fn load(path: &Path, stride: usize) -> Result<ActorResume, NetError> {
        ActorResume::read(&TensorFile::load(path)?, path, "prc.", stride)
    }
}

/// Adds every actor's place to a checkpoint (`prc.actors`, then each under `prc.actorID.`).
pub fn push_places(file: &mut TensorFile, places: &[ActorResume]) {
    file.metadata
        .insert("prc.actors".into(), places.len().to_string());
    for (id, place) in places.iter().enumerate() {
        place.push(file, &format!("prc.actor{id}."));
    }
}

/// The places [`push_places`] added to a checkpoint read from `path`; None in a checkpoint without
/// them (an asynchronous run's, or one of an earlier prc).
pub fn read_places(
    file: &TensorFile,
    path: &Path,
    stride: usize,
) -> Result<Option<Vec<ActorResume>>, NetError> {
    let Some(n) = file.metadata.get("prc.actors") else {
        return Ok(None);
    };
    let n: usize = n.parse().map_err(|e| NetError::Metadata {
        path: path.to_path_buf(),
        reason: format!("prc.actors: {e}"),
    })?;
    (0..n)
        .map(|id| ActorResume::read(file, path, &format!("prc.actor{id}."), stride))
        .collect::<Result<Vec<_>, _>>()
        .map(Some)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_in_lockstep_order_give_each_copy_its_resets_and_current_episode() {
        let l = RowLayout::new(1, 1);
        let s = l.stride();
        // 2 actors × 2 copies: rows go a0e0 a0e1 a1e0 a1e1, a0e0 ...; row r carries r as observation.
        let mut rows = vec![0f32; 12 * s];
        for (r, row) in rows.chunks_exact_mut(s).enumerate() {
            row[l.obs()] = r as f32;
        }
        // Actor 1's copy 0 ends an episode at its second vector step (row 6); actor 0's copy 1 at
        // its third (row 9), truncated.
        rows[6 * s + l.terminated()] = 1.0;
        rows[9 * s + l.truncated()] = 1.0;
        let all = ActorResume::from_rows(&[&rows[..5 * s], &rows[5 * s..]], l, 2, 2).unwrap();
        let obs =
            |e: &EnvResume| -> Vec<f32> { e.rows.chunks_exact(s).map(|r| r[l.obs()]).collect() };
        assert_eq!((all[0].base_steps, all[1].base_steps), (6, 6));
        assert_eq!(obs(&all[0].envs[0]), [0.0, 4.0, 8.0]);
        assert_eq!((all[0].envs[1].resets, obs(&all[0].envs[1])), (1, vec![]));
        assert_eq!(
            (all[1].envs[0].resets, obs(&all[1].envs[0])),
            (1, vec![10.0])
        );
        assert_eq!(obs(&all[1].envs[1]), [3.0, 7.0, 11.0]);
        // Ending inside a vector step: no place to resume at.
        assert!(ActorResume::from_rows(&[&rows[..11 * s]], l, 2, 2).is_none());

        let dir = tempfile::tempdir().unwrap();
        let path = ActorResume::path(dir.path(), 1);
        all[1].save(&path).unwrap();
        assert_eq!(ActorResume::load(&path, s).unwrap(), all[1]);
        assert!(ActorResume::load(&path, s + 1).is_err());
        // A checkpoint keeps them all.
        let mut file = TensorFile::default();
        assert_eq!(read_places(&file, &path, s).unwrap(), None);
        push_places(&mut file, &all);
        assert_eq!(read_places(&file, &path, s).unwrap(), Some(all));
    }
}
