//! Network files: safetensors (loadable from PyTorch) with metadata naming what the network is, the env
//! and its dimensions, so that a model of another env or shape is an error on load, not garbage.
//! Written atomically (temporary file, then rename).

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::error::NetError;
use crate::output::Existing;

/// Tensors (name, shape, values) and string metadata.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TensorFile {
    pub tensors: Vec<(String, Vec<usize>, Vec<f32>)>,
    pub metadata: HashMap<String, String>,
}

impl TensorFile {
    pub fn tensor(&self, name: &str) -> Option<(&[usize], &[f32])> {
        self.tensors
            .iter()
            .find(|(n, _, _)| n == name)
            .map(|(_, s, v)| (s.as_slice(), v.as_slice()))
    }

    /// The metadata entry `key`, or an error naming the file and the key.
    pub fn require(&self, path: &Path, key: &str) -> Result<&str, NetError> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| NetError::Metadata {
                path: path.to_path_buf(),
                reason: format!("missing metadata entry '{key}'"),
            })
    }

    /// Adds an MLP's tensors in the shared layout (`PREFIXl{i}.weight`, `PREFIXl{i}.bias`) from its flat
    /// parameters.
    pub fn push_mlp(&mut self, prefix: &str, spec: &super::MlpSpec, params: &[f32]) {
        let mut offset = 0;
        for (name, shape) in spec.param_shapes() {
            let n: usize = shape.iter().product();
            self.tensors.push((
                format!("{prefix}{name}"),
                shape,
                params[offset..offset + n].to_vec(),
            ));
            offset += n;
        }
    }

    /// An MLP's flat parameters from its tensors under `prefix` (read from `path`): each must be there
    /// with its shape.
    pub fn mlp_params(
        &self,
        path: &Path,
        prefix: &str,
        spec: &super::MlpSpec,
    ) -> Result<Vec<f32>, NetError> {
        let mut params = Vec::with_capacity(spec.num_params());
        for (name, shape) in spec.param_shapes() {
            let name = format!("{prefix}{name}");
            let (s, v) = self.tensor(&name).ok_or_else(|| NetError::Metadata {
                path: path.to_path_buf(),
                reason: format!("tensor '{name}' is missing"),
            })?;
            if s != shape.as_slice() {
                return Err(NetError::Metadata {
                    path: path.to_path_buf(),
                    reason: format!("tensor '{name}' has shape {s:?}, expected {shape:?}"),
                });
            }
            params.extend_from_slice(v);
        }
        Ok(params)
    }

    /// Writes the file as one atomic output (see [`crate::output`]).
    pub fn save(&self, path: &Path, existing: Existing) -> Result<(), NetError> {
        let write_err = |reason: String| NetError::Write {
            path: path.to_path_buf(),
            reason,
        };
        let bytes: Vec<Vec<u8>> = self
            .tensors
            .iter()
            .map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect())
            .collect();
        let views = self
            .tensors
            .iter()
            .zip(&bytes)
            .map(|((name, shape, _), b)| {
                TensorView::new(Dtype::F32, shape.clone(), b)
                    .map(|v| (name.clone(), v))
                    .map_err(|e| write_err(format!("{e:?}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let meta = Some(self.metadata.clone());
        let serialized = safetensors::tensor::serialize(views, &meta)
            .map_err(|e| write_err(format!("{e:?}")))?;
        let canonical = canonical_header(&serialized).map_err(write_err)?;
        Ok(crate::output::write_file(path, existing, &canonical)?)
    }

    pub fn load(path: &Path) -> Result<Self, NetError> {
        let bad = |reason: String| NetError::Corrupt {
            path: path.to_path_buf(),
            reason,
        };
        let bytes = crate::input::read(path).map_err(|e| NetError::Read {
            path: path.to_path_buf(),
            reason: e.reason(),
        })?;
        let st = SafeTensors::deserialize(&bytes)
            .map_err(|e| bad(format!("not a safetensors file ({e:?})")))?;
        let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| bad(format!("{e:?}")))?;
        let mut tensors = vec![];
        let mut names: Vec<String> = st.names().into_iter().cloned().collect();
        names.sort();
        for name in names {
            let view = st
                .tensor(&name)
                .map_err(|e| bad(format!("{name}: {e:?}")))?;
            if view.dtype() != Dtype::F32 {
                return Err(bad(format!(
                    "tensor '{name}' is {:?}, expected F32",
                    view.dtype()
                )));
            }
            let values: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            if let Some(i) = values.iter().position(|x| !x.is_finite()) {
                return Err(bad(format!("tensor '{name}' element {i} is {}", values[i])));
            }
            tensors.push((name, view.shape().to_vec(), values));
        }
        Ok(TensorFile {
            tensors,
            metadata: meta.metadata().clone().unwrap_or_default(),
        })
    }
}

/// The same safetensors bytes with the JSON header's keys in sorted order: the library writes the
/// metadata map in a random order, and a file must be a function of what it holds (the same run, the
/// same bytes). The tensors' offsets do not change; the header is padded with spaces to 8 bytes, as the
/// format asks.
fn canonical_header(bytes: &[u8]) -> Result<Vec<u8>, String> {
    let len = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize)
        .ok_or("no header")?;
    let header = bytes.get(8..8 + len).ok_or("header past the end")?;
    // serde_json's maps are ordered by key (its `preserve_order` feature is off).
    let value: serde_json::Value =
        serde_json::from_slice(header).map_err(|e| format!("header: {e}"))?;
    let mut json = serde_json::to_vec(&value).map_err(|e| format!("header: {e}"))?;
    json.resize(json.len().next_multiple_of(8), b' ');
    let mut out = Vec::with_capacity(8 + json.len() + bytes.len() - 8 - len);
    out.extend_from_slice(&(json.len() as u64).to_le_bytes());
    out.extend_from_slice(&json);
    out.extend_from_slice(&bytes[8 + len..]);
    Ok(out)
}

/// What a network file holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelKind {
    /// û(s, a) ∈ [-1, 1].
    RewardModel,
    /// π_b⁰(s) ∈ [-1, 1]^N.
    DeterministicClone,
    /// π_b(·|s) = N(mean, std²): output is mean then log-std.
    GaussianClone,
    /// π_b(·|s): a = tanh(u), u ~ N(mean, std²); output is mean then log-std (a SAC actor's layout and
    /// density on the unit box).
    TanhGaussianClone,
    /// A SAC policy on the whole action box: output is mean then log-std, a = tanh(mean + std·ε).
    SacPolicy,
    /// An offline baseline's (IQL, IPL) deterministic action: the tanh mean of its Gaussian, in [-1, 1]^N.
    OfflinePolicy,
}

impl ModelKind {
    /// The input and output widths a network of this kind has for an env of these dimensions.
    pub fn widths(self, obs_dim: usize, act_dim: usize) -> (usize, usize) {
        match self {
            ModelKind::RewardModel => (obs_dim + act_dim, 1),
            ModelKind::DeterministicClone | ModelKind::OfflinePolicy => (obs_dim, act_dim),
            ModelKind::GaussianClone | ModelKind::TanhGaussianClone | ModelKind::SacPolicy => {
                (obs_dim, 2 * act_dim)
            }
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            ModelKind::RewardModel => "reward-model",
            ModelKind::DeterministicClone => "bc-deterministic",
            ModelKind::GaussianClone => "bc-gaussian",
            ModelKind::TanhGaussianClone => "bc-tanh-gaussian",
            ModelKind::SacPolicy => "sac-policy",
            ModelKind::OfflinePolicy => "offline-policy",
        }
    }
}

/// An MLP as stored: its kind, env, shape and flat parameters (the shared layout).
#[derive(Clone, Debug, PartialEq)]
pub struct MlpFile {
    pub kind: ModelKind,
    pub env: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub spec: super::MlpSpec,
    pub params: Vec<f32>,
}

impl MlpFile {
    /// Writes the file as one atomic output (see [`crate::output`]).
    pub fn save(&self, path: &Path, existing: Existing) -> Result<(), NetError> {
        let mut file = TensorFile::default();
        file.push_mlp("", &self.spec, &self.params);
        let meta = &mut file.metadata;
        meta.insert("prc.kind".into(), self.kind.name().into());
        meta.insert("prc.env".into(), self.env.clone());
        meta.insert("prc.obs_dim".into(), self.obs_dim.to_string());
        meta.insert("prc.act_dim".into(), self.act_dim.to_string());
        meta.insert(
            "prc.spec".into(),
            serde_json::to_string(&self.spec).expect("a spec serialises"),
        );
        file.save(path, existing)
    }

    /// Loads a network file of one of `kinds` for `env` (which one, the file says).
    pub fn load_one_of(
        path: &Path,
        kinds: &[ModelKind],
        env: crate::env::EnvId,
    ) -> Result<Self, NetError> {
        let file = TensorFile::load(path)?;
        let got = file.require(path, "prc.kind")?;
        match kinds.iter().find(|k| k.name() == got) {
            Some(&kind) => Self::load(path, kind, env),
            None => Err(NetError::Metadata {
                path: path.to_path_buf(),
                reason: format!(
                    "holds a {got}, expected one of {}",
                    kinds
                        .iter()
                        .map(|k| k.name())
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            }),
        }
    }

    /// Loads a network file and checks that it is a `kind` for `env` (obs/act dims included).
    pub fn load(path: &Path, kind: ModelKind, env: crate::env::EnvId) -> Result<Self, NetError> {
        let file = TensorFile::load(path)?;
        let meta_err = |reason: String| NetError::Metadata {
            path: path.to_path_buf(),
            reason,
        };
        let got_kind = file.require(path, "prc.kind")?;
        if got_kind != kind.name() {
            return Err(meta_err(format!(
                "holds a {got_kind}, expected a {}",
                kind.name()
            )));
        }
        let got_env = file.require(path, "prc.env")?.to_string();
        let got: crate::env::EnvId = got_env.parse().map_err(|e| meta_err(format!("{e}")))?;
        let (obs_dim, act_dim) = (
            file.require(path, "prc.obs_dim")?
                .parse::<usize>()
                .map_err(|e| meta_err(format!("prc.obs_dim: {e}")))?,
            file.require(path, "prc.act_dim")?
                .parse::<usize>()
                .map_err(|e| meta_err(format!("prc.act_dim: {e}")))?,
        );
        if got.task != env.task || obs_dim != env.obs_dim() || act_dim != env.act_dim() {
            return Err(meta_err(format!(
                "a model of {got_env} (obs {obs_dim}, act {act_dim}), expected one of {env} (obs {}, act {})",
                env.obs_dim(),
                env.act_dim()
            )));
        }
        let spec: super::MlpSpec = serde_json::from_str(file.require(path, "prc.spec")?)
            .map_err(|e| meta_err(format!("prc.spec: {e}")))?;
        let (want_in, want_out) = kind.widths(obs_dim, act_dim);
        if (spec.input, spec.output) != (want_in, want_out) || spec.hidden.contains(&0) {
            return Err(meta_err(format!(
                "its network maps {} inputs to {} outputs (hidden {:?}); a {} of {env} maps {want_in} to {want_out}",
                spec.input,
                spec.output,
                spec.hidden,
                kind.name()
            )));
        }
        let params = file.mlp_params(path, "", &spec)?;
        Ok(MlpFile {
            kind,
            env: got_env,
            obs_dim,
            act_dim,
            spec,
            params,
        })
    }

    /// The centre PRC's box is drawn around, from a deterministic clone π_b⁰ as is or from a Gaussian
    /// clone's mean head (see [`MlpFile::gaussian_mean_clone`]); either way a deterministic clone.
    pub fn load_clone_centre(path: &Path, env: crate::env::EnvId) -> Result<Self, NetError> {
        let m = Self::load_one_of(
            path,
            &[
                ModelKind::DeterministicClone,
                ModelKind::TanhGaussianClone,
                ModelKind::GaussianClone,
            ],
            env,
        )?;
        Ok(m.gaussian_mean_clone().unwrap_or(m))
    }

    /// The deterministic clone a Gaussian clone plays: its mean head alone, squashed by tanh, so
    /// s ↦ tanh(μ_b(s)) (what `evaluate` plays for it and what a SAC actor started from it executes).
    /// The last layer's first `act_dim` rows and biases are the mean head (output is mean then log-std).
    /// None for a network that is not a Gaussian clone.
    pub fn gaussian_mean_clone(&self) -> Option<MlpFile> {
        if !matches!(
            self.kind,
            ModelKind::GaussianClone | ModelKind::TanhGaussianClone
        ) {
            return None;
        }
        let a = self.act_dim;
        let layers = self.spec.layers();
        let (last_in, _) = *layers.last().expect("an MLP has a layer");
        let before_last: usize = layers[..layers.len() - 1]
            .iter()
            .map(|(i, o)| i * o + o)
            .sum();
        let weight = &self.params[before_last..before_last + 2 * a * last_in];
        let bias = &self.params[before_last + 2 * a * last_in..];
        let mut params = self.params[..before_last].to_vec();
        params.extend_from_slice(&weight[..a * last_in]);
        params.extend_from_slice(&bias[..a]);
        Some(MlpFile {
            kind: ModelKind::DeterministicClone,
            env: self.env.clone(),
            obs_dim: self.obs_dim,
            act_dim: a,
            spec: super::MlpSpec::new(
                self.spec.input,
                &self.spec.hidden,
                a,
                self.spec.hidden_activation,
                super::Output::Tanh,
            ),
            params,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::{Hidden, MlpSpec, Output};

    fn sample(kind: ModelKind) -> MlpFile {
        let spec = MlpSpec::new(14, &[8, 8], 1, Hidden::Relu, Output::Tanh);
        let params = (0..spec.num_params())
            .map(|i| i as f32 * 0.001 - 0.1)
            .collect();
        MlpFile {
            kind,
            env: "hopper-v5".into(),
            obs_dim: 11,
            act_dim: 3,
            spec,
            params,
        }
    }

    #[test]
    fn the_same_tensors_and_metadata_give_the_same_bytes_whatever_the_maps_order() {
        let dir = tempfile::tempdir().unwrap();
        let file = |i: usize| {
            // A new map each time: each has its own hasher and so its own order.
            let metadata: HashMap<String, String> = (0..24)
                .map(|k| (format!("key-{k}"), format!("value {k}")))
                .collect();
            let f = TensorFile {
                tensors: vec![
                    ("b".into(), vec![2], vec![1.0, 2.0]),
                    ("a".into(), vec![3], vec![3.0, 4.0, 5.0]),
                ],
                metadata,
            };
            let path = dir.path().join(format!("{i}.safetensors"));
            f.save(&path, Existing::Refuse).unwrap();
            (std::fs::read(&path).unwrap(), f, path)
        };
        let (first, f, path) = file(0);
        for i in 1..8 {
            assert_eq!(file(i).0, first, "file {i}");
        }
        let header = u64::from_le_bytes(first[..8].try_into().unwrap()) as usize;
        assert_eq!(header % 8, 0);
        let text = std::str::from_utf8(&first[8..8 + header]).unwrap();
        assert!(text.find("key-0").unwrap() < text.find("key-1\"").unwrap());
        let mut back = TensorFile::load(&path).unwrap();
        back.tensors.sort_by(|a, b| a.0.cmp(&b.0));
        let mut want = f.clone();
        want.tensors.sort_by(|a, b| a.0.cmp(&b.0));
        assert_eq!(back, want);
    }

    #[test]
    fn a_gaussian_clones_mean_head_plays_tanh_of_its_mean() {
        let spec = MlpSpec::new(11, &[8, 8], 6, Hidden::Relu, Output::Linear);
        let params: Vec<f32> = (0..spec.num_params())
            .map(|i| ((i * 37 % 101) as f32 - 50.0) / 200.0)
            .collect();
        let g = MlpFile {
            kind: ModelKind::TanhGaussianClone,
            env: "hopper-v5".into(),
            obs_dim: 11,
            act_dim: 3,
            spec: spec.clone(),
            params: params.clone(),
        };
        let det = g.gaussian_mean_clone().unwrap();
        assert_eq!(det.kind, ModelKind::DeterministicClone);
        assert_eq!(det.spec.num_params(), det.params.len());
        let mut full = crate::nets::inference::MlpForward::new(&spec, 2);
        full.load_flat(&params).unwrap();
        let mut mean = crate::nets::inference::MlpForward::new(&det.spec, 2);
        mean.load_flat(&det.params).unwrap();
        let obs: Vec<f32> = (0..22).map(|i| (i as f32 * 0.7).sin()).collect();
        let out = full.forward(&obs, 2).to_vec();
        let got = mean.forward(&obs, 2).to_vec();
        for row in 0..2 {
            for j in 0..3 {
                let want = out[row * 6 + j].tanh();
                assert!((got[row * 3 + j] - want).abs() < 1e-6, "{row} {j}");
            }
        }
        // It saves and loads as a deterministic clone of the env.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.safetensors");
        det.save(&path, Existing::Refuse).unwrap();
        let hopper: crate::env::EnvId = "hopper-v5".parse().unwrap();
        assert_eq!(
            MlpFile::load(&path, ModelKind::DeterministicClone, hopper).unwrap(),
            det
        );
        assert!(
            sample(ModelKind::RewardModel)
                .gaussian_mean_clone()
                .is_none()
        );
        // As a centre, the Gaussian file and its mean head load the same.
        let gpath = dir.path().join("g.safetensors");
        g.save(&gpath, Existing::Refuse).unwrap();
        assert_eq!(MlpFile::load_clone_centre(&gpath, hopper).unwrap(), det);
        assert_eq!(MlpFile::load_clone_centre(&path, hopper).unwrap(), det);
    }

    #[test]
    fn round_trips_bit_for_bit_and_refuses_the_wrong_model() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("u.safetensors");
        let m = sample(ModelKind::RewardModel);
        m.save(&path, Existing::Refuse).unwrap();
        let hopper: crate::env::EnvId = "hopper-v5".parse().unwrap();
        assert_eq!(
            MlpFile::load(&path, ModelKind::RewardModel, hopper).unwrap(),
            m
        );
        // The D4RL variant of the same task has the same dims: allowed.
        assert!(
            MlpFile::load(
                &path,
                ModelKind::RewardModel,
                "hopper-d4rl".parse().unwrap()
            )
            .is_ok()
        );
        let e = MlpFile::load(&path, ModelKind::DeterministicClone, hopper)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("u.safetensors") && e.contains("expected a bc-deterministic"),
            "{e}"
        );
        let e = MlpFile::load(
            &path,
            ModelKind::RewardModel,
            "walker2d-v5".parse().unwrap(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("expected one of walker2d-v5"), "{e}");
        std::fs::write(&path, b"garbage").unwrap();
        assert!(matches!(
            MlpFile::load(&path, ModelKind::RewardModel, hopper),
            Err(NetError::Corrupt { .. })
        ));
        assert!(matches!(
            MlpFile::load(&dir.path().join("missing"), ModelKind::RewardModel, hopper),
            Err(NetError::Read { .. })
        ));
    }
}
